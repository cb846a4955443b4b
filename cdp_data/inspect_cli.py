"""``cdp-inspect``: check episodes (sim logs, bare ``.mcap`` bags, rosbag2 bag folders) and summarize what they hold.

Each stream is shown in the contract's conventions, after the topic map's axes and units, with its
ranges, so a glance says whether Fz is positive when pressing; then the outcome and the phases the
robot's settings give, and thresholds suggested from the force profile.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click
import numpy as np

from cdp_data.bags import episode_paths
from cdp_data.drivers import episode_driver
from cdp_data.errors import EpisodeFileError, TopicMapError
from cdp_data.mcap_reader import Episode, read_episode
from cdp_data.metrics import Sidecars, episode_facts, judge_outcome
from cdp_data.robot import RobotSettings, settings_from_options
from cdp_data.segment import UnsegmentableEpisode
from cdp_data.shards import action_source
from cdp_data.thresholds import force_profile
from cdp_sim.config import POLICY_RATE_HZ
from cdp_sim.errors import ConfigError

_RANGES = {"wrench": (("F", "N", "{:.2f}"), ("T", "N m", "{:.3f}")), "tcp_pose": (("", "m", "{:.4f}"),),
           "target_pose": (("", "m", "{:.4f}"),), "action": (("d", "m", "{:.5f}"),),
           "plug_in_hand": (("", "m", "{:.4f}"),), "grasp_slip": (("", "m", "{:.6f}"),)}


@click.command()
@click.argument("episodes", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--robot", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="The robot's settings file (topic map, thresholds, outcome rule); see docs/robot_bags.md.")
@click.option("--topic-map", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="TOML file mapping the topic contract onto this recording's topic names.")
def main(episodes: tuple[Path, ...], robot: Path | None, topic_map: Path | None) -> None:
    """Read each episode (a .mcap file, a rosbag2 bag folder, or a folder of them) through the topic contract;
    print its streams, or one error line per bad episode."""
    try:
        settings = settings_from_options(robot, topic_map)
    except (TopicMapError, ConfigError) as err:
        click.echo(f"cdp-inspect: error: {err}", err=True)
        sys.exit(2)
    bad = 0
    sidecars = Sidecars()
    for given in episodes:
        paths = episode_paths(given)
        if not paths:
            click.echo(f"cdp-inspect: error: {given}: no episodes in it (.mcap files or rosbag2 bag folders)", err=True)
            bad += 1
        for path in paths:
            try:
                episode = read_episode(path, settings.topic_map)
                lines = _summary(episode, settings, sidecars.of(path).for_file(path.name))
            except (EpisodeFileError, ConfigError) as err:
                click.echo(f"cdp-inspect: error: {err}", err=True)
                bad += 1
                continue
            click.echo("\n".join(lines))
    if bad:
        sys.exit(1)


def _summary(episode: Episode, settings: RobotSettings, sidecar: dict) -> list[str]:
    mapping = settings.topic_map
    duration = (episode.end_ns - episode.start_ns) / 1e9
    meta = episode.metadata
    shown = {"connector": meta.get("connector"), "seed": meta.get("seed"), "driver": episode_driver(meta),
             "outcome": meta.get("outcome"), "termination_reason": meta.get("termination_reason")}
    facts = ", ".join(f"{k}={v}" for k, v in shown.items() if v is not None)
    lines = [f"{episode.path}: {duration:.2f} s{'; ' + facts if facts else ''}"]
    for key, stream in sorted({**episode.series, **episode.images}.items()):
        n = len(stream.stamps_ns)
        rate = (n - 1) / ((stream.stamps_ns[-1] - stream.stamps_ns[0]) / 1e9) if n > 1 else 0.0
        described = mapping.describe(key)
        lines.append(f"  {key:20s} {mapping.topic(key):34s} {n:6d} msgs  {rate:7.1f} Hz"
                     + (f"  ({described})" if described else ""))
        if key in _RANGES:
            lines += [f"  {'':20s} {part}" for part in _ranges(key, episode.series[key].values)]
        elif key == "latch":
            lines.append(f"  {'':20s} {_latch_summary(episode)}")
        elif key == "grasp_slip_force":
            lo, hi = episode.series[key].values.min(), episode.series[key].values.max()
            lines.append(f"  {'':20s} {lo:.2f} N" + (f" to {hi:.2f} N" if hi > lo else ""))
    if episode.recovery:
        lines.append(f"  {'warning' if episode.cut_short else 'note'}: {episode.recovery}")
    lines.append(f"  outcome: {_outcome(episode, settings, sidecar)}")
    lines += [f"  note: {note}" for note in _stand_ins(episode, mapping)]
    thresholds = f"{settings.source}'s [segmentation]" if "segmentation" in settings.given else "default thresholds"
    try:
        seg = settings.segment(episode, POLICY_RATE_HZ, sidecar)
        changes = ", ".join(f"{p} {(t - episode.start_ns) / 1e9:.2f} s" for t, p in seg.labels.changes())
        lines.append(f"  phases ({thresholds}, {POLICY_RATE_HZ:g} Hz steps): {changes}")
        lines += [f"  warning: {w}" for w in seg.warnings]
    except UnsegmentableEpisode as err:
        lines.append(f"  phases ({thresholds}): none, {err}")
    lines += [f"  {line}" for line in force_profile(episode, settings.segmentation.filter_window_s).lines()]
    return lines


def _ranges(key: str, values: np.ndarray) -> list[str]:
    """Each 3-vector's range per axis, in the contract's axes and units."""
    parts = []
    for j, (prefix, unit, fmt) in enumerate(_RANGES[key]):
        cells = [f"{prefix}{axis} {_shown(fmt, lo)} to {_shown(fmt, hi)}" for axis, lo, hi in
                 zip("xyz", values[:, 3 * j:3 * j + 3].min(0), values[:, 3 * j:3 * j + 3].max(0), strict=True)]
        parts.append(", ".join(cells) + f" {unit}")
    return parts


def _latch_summary(episode: Episode) -> str:
    latch = episode.series["latch"]
    clicked = np.flatnonzero(latch.values)
    if not clicked.size:
        return "never clicked in"
    return f"clicked in at {(latch.stamps_ns[clicked[0]] - episode.start_ns) / 1e9:.2f} s"


def _shown(fmt: str, value: float) -> str:
    text = fmt.format(value)
    return text[1:] if text.startswith("-") and float(text) == 0 else text  # no "-0.00"


_SOURCES = {"metadata": "the episode's metadata", "sidecar": "the episodes.toml beside it",
            "topic": "its outcome topic"}


def _outcome(episode: Episode, settings: RobotSettings, sidecar: dict) -> str:
    facts = episode_facts(episode, sidecar, settings.outcome)
    outcome, reason, mated_ns = judge_outcome(episode, facts, settings.outcome.mated_margin_m)
    if facts.source == "none":
        return ("unknown: nothing gives it (the episode's metadata, an episodes.toml beside it, an outcome topic, "
                "or a mated height in the robot file's [outcome])")
    if facts.source != "mated height":
        return f"{outcome} ({reason}), from {_SOURCES[facts.source]}"
    when = "never" if mated_ns is None else f"at {(mated_ns - episode.start_ns) / 1e9:.2f} s"
    return f"{outcome}, from the mated height {facts.mated_tcp_z_m:g} m: the TCP got mated {when}"


def _stand_ins(episode: Episode, mapping) -> list[str]:
    """What cdp-segment puts in place of a stream the episode lacks."""
    notes = []
    source = action_source(episode)
    if source != "action":
        notes.append(f"no {mapping.topic('action')} (action): cdp-segment derives the actions from consecutive "
                     f"{source} samples")
    if "target_pose" not in episode.series:
        notes.append(f"no {mapping.topic('target_pose')} (target_pose): observation.state's target is the TCP")
    return notes


if __name__ == "__main__":
    main()
