"""``cdp-report``: the paper's metrics over runs of episodes, as tables, plots and Rerun recordings."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import click

from cdp_data.errors import EpisodeFileError, TopicMapError
from cdp_data.metrics import GROUP_KEYS, Sidecars
from cdp_data.report import (
    EpisodeRecord,
    LeftOut,
    ReportOptions,
    RunInput,
    build_content,
    find_episodes,
    load_episode,
    terminal_summary,
    write_report,
)
from cdp_data.robot import RobotSettings, settings_from_options
from cdp_sim.errors import ConfigError

NAME = "cdp-report"


def _fail(message: str, code: int = 2) -> None:
    click.echo(f"{NAME}: error: {message}", err=True)
    sys.exit(code)


def parse_run(arg: str) -> RunInput:
    """``DIR`` (labelled by its name) or ``LABEL=DIR``."""
    label, sep, path = arg.partition("=")
    if sep and label and not Path(arg).exists():
        return RunInput(label, Path(path))
    return RunInput(Path(arg).name or str(arg), Path(arg))


def parse_group_by(text: str) -> tuple[str, ...]:
    keys = tuple(k.strip() for k in text.split(",") if k.strip())
    bad = [k for k in keys if k not in GROUP_KEYS]
    if not keys or bad:
        raise click.BadParameter(f"'{text}': give a comma-separated list of {', '.join(GROUP_KEYS)}",
                                 param_hint="--group-by")
    return keys


@click.command()
@click.argument("runs", nargs=-1, metavar="RUN…")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Report directory: report.html, report.md, CSVs, plots/ (and rrd/ with --rrd).")
@click.option("--group-by", "group_by", default="connector,driver", show_default=True,
              help=f"Comma-separated grouping of the results table, from {', '.join(GROUP_KEYS)}.")
@click.option("--rrd", is_flag=True, help="Also write one Rerun recording (.rrd) per episode under OUT/rrd/.")
@click.option("--compare", is_flag=True,
              help="Put the runs side by side per connector (label runs as LABEL=DIR, e.g. V=runs/v V+F=runs/vf).")
@click.option("--paper-reference", is_flag=True, help="Add the paper's own numbers as reference rows and bars.")
@click.option("--robot", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="The robot's settings file (topic map, thresholds, outcome rule), as cdp-segment takes it; "
                   "see docs/robot_bags.md.")
@click.option("--topic-map", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="TOML file mapping the topic contract onto the recordings' topic names (real bags).")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the point jitter in the plots.")
@click.option("--view", "view_episode", type=click.Path(path_type=Path), default=None,
              help="Open one episode (.mcap or bag folder, converted first, or .rrd) in the Rerun viewer, if one "
                   "is available.")
def main(runs: tuple[str, ...], out: Path | None, group_by: str, rrd: bool, compare: bool, paper_reference: bool,
         robot: Path | None, topic_map: Path | None, seed: int, view_episode: Path | None) -> None:
    """Report success rate, completion time and vertical forces of the episodes in RUN… (paper, Tables I/II).

    A run is a directory of .mcap files and rosbag2 bag folders, or one episode (a .mcap file or a bag folder)."""
    try:
        settings = settings_from_options(robot, topic_map)
    except (TopicMapError, ConfigError) as err:
        _fail(str(err))
    if view_episode is not None:
        _view(view_episode, out, settings)
        if not runs:
            return
    if not runs or out is None:
        raise click.UsageError("give RUN… and --out REPORT_DIR (or --view EPISODE)")
    options = ReportOptions(group_by=parse_group_by(group_by), compare=compare, paper_reference=paper_reference,
                            seed=seed, robot=settings.record())
    inputs = [parse_run(arg) for arg in runs]
    labels = [run.label for run in inputs]
    if len(set(labels)) != len(labels):
        twice = next(label for label in labels if labels.count(label) > 1)
        _fail(f"two runs are labelled '{twice}': name them LABEL=DIR")
    records, left_out = _gather(inputs, out, settings, rrd)
    if not records:
        reasons = "; ".join(f"{item.what}: {item.why}" for item in left_out[:3])
        more = f"; and {len(left_out) - 3} more" if len(left_out) > 3 else ""
        _fail(f"nothing to report in {', '.join(runs)}: {reasons}{more}", code=1)
    content = build_content(inputs, records, left_out, options)
    files = write_report(content, out)
    click.echo(terminal_summary(content, files))


def _gather(inputs: list[RunInput], out: Path, settings: RobotSettings,
            rrd: bool) -> tuple[list[EpisodeRecord], list[LeftOut]]:
    jobs, left_out, sidecars = [], [], Sidecars()
    for run in inputs:
        files, left = find_episodes(run)
        left_out += left
        try:
            for path in files:
                sidecars.of(path)
        except ConfigError as err:
            _fail(str(err))
        jobs += [(run, path) for path in files]
    export = None
    if rrd:
        from cdp_data.rerun_export import export_episode as export
    records = []
    if not jobs:
        return records, left_out
    # A log (stderr not a terminal) gets no bar: only the lines that say what was left out.
    with click.progressbar(jobs, label="episodes", show_eta=True, show_pos=True, file=sys.stderr,
                           hidden=not sys.stderr.isatty(),
                           item_show_func=lambda job: job[1].name if job else "") as bar:
        for run, path in bar:
            sidecar = sidecars.of(path)
            try:
                episode, record = load_episode(path, run.label, sidecar, settings)
            except EpisodeFileError as err:
                left_out.append(LeftOut(str(path), err.problem))
                continue
            if export is not None:
                record.rrd = export(episode, out / "rrd" / run.label / f"{path.stem}.rrd", record.metrics, settings,
                                    sidecar.for_file(path.name))
            records.append(record)
    return records, left_out


def _view(episode: Path, out: Path | None, settings: RobotSettings) -> None:
    from cdp_data.rerun_export import export_episode, view

    rrd_path = episode
    if episode.suffix != ".rrd":
        try:
            sidecar = Sidecars().of(episode)
            loaded, record = load_episode(episode, "", sidecar, settings)
        except (EpisodeFileError, ConfigError) as err:
            _fail(str(err), code=1)
        rrd_path = (out or Path(tempfile.gettempdir()) / "cdp-view") / f"{episode.stem}.rrd"
        export_episode(loaded, rrd_path, record.metrics, settings, sidecar.for_file(episode.name))
    elif not episode.is_file():
        _fail(f"{episode}: no such file", code=1)
    problem = view(rrd_path)
    if problem:
        _fail(f"cannot open the viewer here ({problem}); the recording is {rrd_path} (open it with: rerun {rrd_path})",
              code=1)
    click.echo(f"opened {rrd_path} in the Rerun viewer")


if __name__ == "__main__":
    main()
