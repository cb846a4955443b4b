"""``cdp-segment``: label phases from force thresholds and turn episodes into training shards."""

from __future__ import annotations

import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import click

from cdp_data.bags import episode_paths
from cdp_data.errors import DatasetError, EpisodeFileError, IncompatibleEpisode, TopicMapError
from cdp_data.mcap_reader import read_episode
from cdp_data.metrics import Sidecars
from cdp_data.robot import DEFAULT_SETTINGS, RobotSettings, settings_from_options
from cdp_data.segment import UnsegmentableEpisode, check_against_demonstrator
from cdp_data.shards import IMAGE_SOURCES, TACTILE, WRIST, ShardWriter, action_source
from cdp_sim.config import POLICY_RATE_HZ
from cdp_sim.errors import ConfigError


def episode_files(inputs: tuple[Path, ...]) -> list[Path]:
    """The episodes the inputs name: ``.mcap`` files, bag folders, and the episodes of the other directories."""
    return [episode for path in inputs for episode in episode_paths(path)]


def _fail(message: str, code: int = 2) -> None:
    click.echo(f"cdp-segment: error: {message}", err=True)
    sys.exit(code)


@click.command()
@click.argument("runs", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Dataset directory.")
@click.option("--robot", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="The robot's settings file (topic map, thresholds, outcome rule, dataset choices); "
                   "see docs/robot_bags.md.")
@click.option("--topic-map", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="TOML file mapping the topic contract onto the recordings' topic names.")
@click.option("--rate", "rate_hz", default=POLICY_RATE_HZ, show_default=True, type=float,
              help="Rows per second (policy rate).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Segmentation thresholds (TOML with the fields of SegmentConfig).")
@click.option("--check", is_flag=True, help="Compare the boundaries with the demonstrator's own phase log.")
@click.option("--no-tactile", is_flag=True, help="Leave the tactile images out (recordings without tactile pads).")
@click.option("--format", "fmt", type=click.Choice(["parquet", "lerobot"]), default="parquet", show_default=True,
              help="Our shards (for cdp-train), or a LeRobot v3 dataset.")
@click.option("--replace", is_flag=True,
              help="With --format lerobot: rebuild the LeRobot dataset in --out from RUNS instead of adding to it.")
@click.option("--lerobot-images", is_flag=True,
              help="With --format lerobot: store the cameras as images in the data Parquet instead of VP9 videos "
                   "(no video decoder needed to read them).")
def main(runs: tuple[Path, ...], out: Path, robot: Path | None, topic_map: Path | None, rate_hz: float,
         config_path: Path | None, check: bool, no_tactile: bool, fmt: str, replace: bool,
         lerobot_images: bool) -> None:
    """Segment episodes (RUNS: .mcap files, rosbag2 bag folders, or directories of them) and add them to a dataset.

    A dataset is added to (a LeRobot one rebuilt with --replace); a non-empty --out that is not a dataset made by
    cdp-segment is refused.
    Exits 1 when no episode could be used."""
    try:
        settings = settings_from_options(robot, topic_map, config_path)
    except (TopicMapError, ConfigError) as err:
        _fail(str(err))
    image_features = [WRIST] if no_tactile or not settings.dataset.tactile else [WRIST, *TACTILE]
    files = episode_files(runs)
    if not files:
        _fail(f"no episodes (.mcap files or rosbag2 bag folders) in {', '.join(map(str, runs))}")
    if replace and fmt != "lerobot":
        _fail("--replace applies to --format lerobot only (shards are only ever added to)")
    if lerobot_images and fmt != "lerobot":
        _fail("--lerobot-images applies to --format lerobot only (shards always store images)")
    try:
        if fmt == "lerobot":
            from cdp_data.lerobot_export import LeRobotWriter

            writer = LeRobotWriter(out, rate_hz, image_features, replace=replace, video=not lerobot_images)
        else:
            writer = ShardWriter(out, rate_hz, image_features)
        summary = segment_into(writer, files, settings, rate_hz, check, progress=True)
    except (DatasetError, OSError) as err:
        _fail(str(err))
    except ConfigError as err:  # an episodes.toml beside the episodes
        _fail(str(err))
    if summary.added:
        click.echo(f"{summary.added} episodes added ({sum(summary.phase_rows.values())} rows at {rate_hz:g} Hz) "
                   f"-> {out}" + (f"; {summary.already} already in the dataset" if summary.already else ""))
        click.echo("phases: " + ", ".join(f"{p} {n}" for p, n in summary.phase_rows.most_common()))
    elif summary.already:
        click.echo(f"0 episodes added to {out}; {summary.already} already in the dataset")
    for note, names in summary.stand_ins.items():
        click.echo(f"note: {note}, in {_count(names)}: {', '.join(names)}")
    for name, note in summary.notes:
        click.echo(f"added {name}: {note}")
    for name, warning in summary.warnings:
        click.echo(f"warning {name}: {warning}")
    for key, names in summary.missing.items():
        hint = ("; a robot without tactile pads: --no-tactile, or tactile = false in the [dataset] table of its "
                "--robot file") if key in _TACTILE_STREAMS else ""
        click.echo(f"skipped {_count(names)} without {key} ({settings.topic_map.topic(key)}): {', '.join(names)}{hint}")
    grouped = {name for names in summary.missing.values() for name in names}
    for name, reason in summary.skipped:
        if name not in grouped:
            click.echo(f"skipped {name}: {reason}")
    if not summary.added and not summary.already:
        _fail(f"no episode added to {out}: none of the {len(files)} episode files could be used", code=1)
    if check:
        _print_check(summary.checks)


_TACTILE_STREAMS = tuple(IMAGE_SOURCES[feature][0] for feature in TACTILE)


def _count(names: list[str]) -> str:
    return f"{len(names)} episode{'s' * (len(names) != 1)}"


@dataclass
class SegmentSummary:
    added: int = 0
    already: int = 0
    notes: list[tuple[str, str]] = field(default_factory=list)  # (file, what the reader recovered) of added ones
    warnings: list[tuple[str, str]] = field(default_factory=list)  # (file, a label the segmentation doubts)
    stand_ins: dict[str, list[str]] = field(default_factory=dict)  # what replaced a missing stream -> added files
    missing: dict[str, list[str]] = field(default_factory=dict)  # image stream the dataset has -> files without it
    skipped: list[tuple[str, str]] = field(default_factory=list)  # every file left out (the missing ones too)
    checks: list = field(default_factory=list)
    phase_rows: Counter = field(default_factory=Counter)


def segment_into(writer, files: list[Path], settings: RobotSettings = DEFAULT_SETTINGS,
                 rate_hz: float = POLICY_RATE_HZ, check: bool = False, progress: bool = False) -> SegmentSummary:
    """Segment ``files`` and add them to ``writer`` (shards or LeRobot), then commit it once. A malformed
    ``episodes.toml`` beside them raises ``ConfigError``."""
    summary = SegmentSummary()
    sidecars = Sidecars()
    mapping = settings.topic_map
    with click.progressbar(files, label="episodes", show_eta=True, show_pos=True, hidden=not progress) as bar:
        for path in bar:
            source = str(path.resolve())
            if writer.has_source(source):
                summary.already += 1
                continue
            try:
                episode = read_episode(path, mapping)
                if episode.cut_short:  # its metadata still says how the whole episode ended
                    raise UnsegmentableEpisode(f"{episode.recovery}; an episode cut short would end on a wrong "
                                               "terminal label")
                if missing := writer.missing_images(episode):
                    summary.missing.setdefault(missing[0], []).append(path.name)
                    raise UnsegmentableEpisode(f"missing topic {mapping.topic(missing[0])} ({missing[0]})")
                seg = settings.segment(episode, rate_hz, sidecars.of(path).for_file(path.name))
                writer.add(episode, seg, source)
            except EpisodeFileError as err:
                summary.skipped.append((path.name, err.problem))
                continue
            except (UnsegmentableEpisode, IncompatibleEpisode) as err:
                summary.skipped.append((path.name, str(err)))
                continue
            if episode.recovery:
                summary.notes.append((path.name, episode.recovery))
            summary.warnings += [(path.name, w) for w in seg.warnings]
            for note in _stand_in_notes(episode, mapping):
                summary.stand_ins.setdefault(note, []).append(path.name)
            if check and (result := check_against_demonstrator(episode, seg)):
                summary.checks.append(result)
            summary.added += 1
            summary.phase_rows.update(seg.phases)
    writer.commit()
    return summary


def _stand_in_notes(episode, mapping) -> list[str]:
    """What the dataset holds in place of the streams an episode lacks (never silent zeros)."""
    notes = []
    if (source := action_source(episode)) != "action":
        notes.append(f"actions are the increments of consecutive {source} samples ({mapping.topic(source)}), for want "
                     f"of an action stream ({mapping.topic('action')})")
    if "target_pose" not in episode.series:
        notes.append(f"observation.state's target is the TCP, for want of a target_pose stream "
                     f"({mapping.topic('target_pose')})")
    return notes


def _print_check(checks) -> None:
    if not checks:
        click.echo("check: no episode has a demonstrator phase log")
        return
    agree = sum(c.agrees for c in checks)
    click.echo(f"check: boundaries within one control step of the demonstrator's on {agree}/{len(checks)} "
               f"episodes ({100 * agree / len(checks):.1f} %)")
    for name in ("alignment", "insertion"):
        diffs = Counter(getattr(c, f"{name}_diff") for c in checks)
        table = ", ".join(f"{d:+d}: {n}" for d, n in sorted(diffs.items()))
        click.echo(f"  {name} start, segmented minus demonstrator (steps): {table}")


if __name__ == "__main__":
    main()
