"""``cdp-segment``: label phases from force thresholds and turn episodes into training shards."""

from __future__ import annotations

import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import click

from cdp_data.errors import DatasetError, EpisodeFileError, IncompatibleEpisode, TopicMapError
from cdp_data.mcap_reader import read_episode
from cdp_data.segment import SegmentConfig, UnsegmentableEpisode, check_against_demonstrator, segment_episode
from cdp_data.shards import TACTILE, WRIST, ShardWriter
from cdp_data.topics import DEFAULT_TOPIC_MAP, load_topic_map
from cdp_sim.errors import ConfigError
from cdp_sim.tomlconfig import dataclass_from_dict, read_toml


def episode_files(inputs: tuple[Path, ...]) -> list[Path]:
    files = []
    for path in inputs:
        files.extend(sorted(path.glob("*.mcap")) if path.is_dir() else [path])
    return files


def _fail(message: str, code: int = 2) -> None:
    click.echo(f"cdp-segment: error: {message}", err=True)
    sys.exit(code)


@click.command()
@click.argument("runs", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Dataset directory.")
@click.option("--topic-map", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="TOML file mapping the topic contract onto the recordings' topic names.")
@click.option("--rate", "rate_hz", default=10.0, show_default=True, type=float, help="Rows per second (policy rate).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Segmentation thresholds (TOML with the fields of SegmentConfig).")
@click.option("--check", is_flag=True, help="Compare the boundaries with the demonstrator's own phase log.")
@click.option("--no-tactile", is_flag=True, help="Leave the tactile images out (recordings without tactile pads).")
@click.option("--format", "fmt", type=click.Choice(["parquet", "lerobot"]), default="parquet", show_default=True,
              help="Our shards (for cdp-train), or a LeRobot v3 dataset.")
@click.option("--replace", is_flag=True,
              help="With --format lerobot: rebuild the LeRobot dataset in --out from RUNS instead of adding to it.")
def main(runs: tuple[Path, ...], out: Path, topic_map: Path | None, rate_hz: float, config_path: Path | None,
         check: bool, no_tactile: bool, fmt: str, replace: bool) -> None:
    """Segment episode files (RUNS: run directories or .mcap files) and add them to a dataset.

    A dataset is only ever added to; a non-empty --out that is not a dataset made by cdp-segment is refused.
    Exits 1 when no episode could be used."""
    try:
        mapping = load_topic_map(topic_map) if topic_map else DEFAULT_TOPIC_MAP
        cfg = dataclass_from_dict(SegmentConfig, read_toml(config_path), str(config_path)) if config_path \
            else SegmentConfig()
    except (TopicMapError, ConfigError) as err:
        _fail(str(err))
    image_features = [WRIST] if no_tactile else [WRIST, *TACTILE]
    files = episode_files(runs)
    if not files:
        _fail(f"no .mcap episode files in {', '.join(map(str, runs))}")
    if replace and fmt != "lerobot":
        _fail("--replace applies to --format lerobot only (shards are only ever added to)")
    try:
        if fmt == "lerobot":
            from cdp_data.lerobot_export import LeRobotWriter

            writer = LeRobotWriter(out, rate_hz, image_features, replace=replace)
        else:
            writer = ShardWriter(out, rate_hz, image_features)
        summary = segment_into(writer, files, mapping, rate_hz, cfg, check, progress=True)
    except (DatasetError, OSError) as err:
        _fail(str(err))
    if summary.added:
        click.echo(f"{summary.added} episodes added ({sum(summary.phase_rows.values())} rows at {rate_hz:g} Hz) "
                   f"-> {out}" + (f"; {summary.already} already in the dataset" if summary.already else ""))
        click.echo("phases: " + ", ".join(f"{p} {n}" for p, n in summary.phase_rows.most_common()))
    elif summary.already:
        click.echo(f"0 episodes added to {out}; {summary.already} already in the dataset")
    for name, note in summary.notes:
        click.echo(f"added {name}: {note}")
    for name, reason in summary.skipped:
        click.echo(f"skipped {name}: {reason}")
    if not summary.added and not summary.already:
        _fail(f"no episode added to {out}: none of the {len(files)} episode files could be used", code=1)
    if check:
        _print_check(summary.checks)


@dataclass
class SegmentSummary:
    added: int = 0
    already: int = 0
    notes: list[tuple[str, str]] = field(default_factory=list)  # (file, what the reader recovered) of added ones
    skipped: list[tuple[str, str]] = field(default_factory=list)
    checks: list = field(default_factory=list)
    phase_rows: Counter = field(default_factory=Counter)


def segment_into(writer, files: list[Path], mapping=DEFAULT_TOPIC_MAP, rate_hz: float = 10.0,
                 cfg: SegmentConfig | None = None, check: bool = False, progress: bool = False) -> SegmentSummary:
    """Segment ``files`` and add them to ``writer`` (shards or LeRobot), then commit it once."""
    cfg = cfg or SegmentConfig()
    summary = SegmentSummary()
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
                missing = writer.missing_images(episode)
                if missing:
                    raise UnsegmentableEpisode(f"missing topic {mapping.topic(missing[0])} ({missing[0]})")
                seg = segment_episode(episode, rate_hz, cfg)
                writer.add(episode, seg, source)
            except EpisodeFileError as err:
                summary.skipped.append((path.name, err.problem))
                continue
            except (UnsegmentableEpisode, IncompatibleEpisode) as err:
                summary.skipped.append((path.name, str(err)))
                continue
            if episode.recovery:
                summary.notes.append((path.name, episode.recovery))
            if check and (result := check_against_demonstrator(episode, seg)):
                summary.checks.append(result)
            summary.added += 1
            summary.phase_rows.update(seg.phases)
    writer.commit()
    return summary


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
