"""How fast ``cdp-report`` turns episodes into metrics and ``.rrd`` recordings, against reading them.

Goal: the report must be bounded by reading the MCAP files, not by the metrics; a Rerun export per
episode should cost about as much as the read again, not many times more.

Run from the repository root::

    python benchmarks/report_speed.py                       # 6 fresh scripted episodes, 5 repeats, a table
    python benchmarks/report_speed.py --runs runs/demos --json  # existing episode files, one JSON object

The episodes are recorded once into a temp dir (``cdp_data.collect.record_episode``, scripted
demonstrator, seeds 0…N-1 of ``--connector``), or taken from ``--runs``. Then, per repeat and in this
order, over all files: **read** — ``read_episode`` with the report's required streams (the
baseline: CRC-checked records, ROS 2 decoding, the contract's checks); **metrics** — the report's
per-episode work on episodes already read (``episode_metrics`` and the Fz trace for the plots);
**read + metrics** — ``cdp_data.report.load_episode``, what ``cdp-report`` does per file;
**export** — ``export_episode`` of episodes already read to ``.rrd`` files in the temp dir;
**read + export**. Then once per repeat the whole report of those episodes (tables, CSVs, PNG plots,
HTML) is written. One untimed warm-up of each precedes the repeats; each figure is the median of the
repeats; episodes/s is the number of files over that time. The speed ratios are against the read
measured in the same run; "x read" below 1 is slower than reading.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from _table import format_table

from cdp_data.mcap_reader import read_episode
from cdp_data.metrics import Sidecar, episode_metrics
from cdp_data.report import (
    REQUIRED_STREAMS,
    EpisodeRecord,
    ReportOptions,
    RunInput,
    build_content,
    fz_trace,
    load_episode,
    write_report,
)
from cdp_data.rerun_export import export_episode


def record_run(out: Path, connector: str, episodes: int) -> list[Path]:
    from cdp_data.collect import Job, record_episode
    from cdp_sim.config import SimConfig

    cfg = SimConfig()
    return [out / record_episode(Job(connector, seed, "scripted"), out, cfg)["file"] for seed in range(episodes)]


def timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def measure(files: list[Path], repeats: int, tmp: Path) -> dict:
    sidecar = Sidecar()
    episodes = [read_episode(p, required=REQUIRED_STREAMS) for p in files]
    rrd_dir = tmp / "rrd"
    runs = [RunInput("bench", files[0].parent)]

    def read_all():
        return [read_episode(p, required=REQUIRED_STREAMS) for p in files]

    def metrics_all():
        return [(episode_metrics(e, "bench"), fz_trace(e)) for e in episodes]

    def load_all():
        return [load_episode(p, "bench", sidecar)[1] for p in files]

    def export_all():
        return [export_episode(e, rrd_dir / f"{e.path.stem}.rrd", episode_metrics(e)) for e in episodes]

    def read_export_all():
        return [export_episode(read_episode(p, required=REQUIRED_STREAMS), rrd_dir / f"{p.stem}.rrd") for p in files]

    def report():
        records = [EpisodeRecord(m, t) for m, t in metrics_all()]
        write_report(build_content(runs, records, [], ReportOptions()), tmp / "report")

    stages = {"read": read_all, "metrics": metrics_all, "read_metrics": load_all, "export": export_all,
              "read_export": read_export_all, "report": report}
    for fn in stages.values():
        fn()
    times: dict[str, list[float]] = {name: [] for name in stages}
    for _ in range(repeats):
        for name, fn in stages.items():
            times[name].append(timed(fn))
    median = {name: statistics.median(t) for name, t in times.items()}
    n = len(files)
    per_s = {name: n / s for name, s in median.items() if name != "report"}
    rrd_bytes = sum(p.stat().st_size for p in rrd_dir.glob("*.rrd"))
    return {
        "episodes": n,
        "repeats": repeats,
        "mcap_bytes": sum(p.stat().st_size for p in files),
        "rrd_bytes": rrd_bytes,
        "wrench_samples": sum(len(e.series["wrench"].stamps_ns) for e in episodes),
        "episode_s": sum((e.end_ns - e.start_ns) / 1e9 for e in episodes),
        "median_s": median,
        "episodes_per_s": per_s,
        "over_read": {name: rate / per_s["read"] for name, rate in per_s.items()},
        "report_s_per_episode": median["report"] / n,
        "repeat_s": times,
    }


def table(f: dict) -> str:
    rate, ratio = f["episodes_per_s"], f["over_read"]
    rows = [
        ("read_episode (baseline)", f"{rate['read']:.1f}", "episodes/s", "1.000x read"),
        ("metrics (episodes already read)", f"{rate['metrics']:.1f}", "episodes/s", f"{ratio['metrics']:.3f}x read"),
        ("read + metrics (cdp-report per file)", f"{rate['read_metrics']:.1f}", "episodes/s",
         f"{ratio['read_metrics']:.3f}x read"),
        (".rrd export (episodes already read)", f"{rate['export']:.1f}", "episodes/s", f"{ratio['export']:.3f}x read"),
        ("read + .rrd export", f"{rate['read_export']:.1f}", "episodes/s", f"{ratio['read_export']:.3f}x read"),
        ("report files (tables, plots, HTML)", f"{1e3 * f['report_s_per_episode']:.1f}", "ms/episode", ""),
        (".rrd size over .mcap size", f"{f['rrd_bytes'] / f['mcap_bytes']:.2f}", "x", ""),
    ]
    lines = format_table(rows)
    lines.append("")
    lines.append(f"{f['episodes']} episodes ({f['episode_s']:.1f} s of sensor time, {f['wrench_samples']} wrench "
                 f"samples, {f['mcap_bytes'] / 1e6:.2f} MB of MCAP); median of {f['repeats']} repeats")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed passes over the files (default 5)")
    parser.add_argument("--episodes", type=int, default=6, help="scripted episodes to record (default 6)")
    parser.add_argument("--connector", default="te_mini_umnl_6", help="connector of the recorded episodes")
    parser.add_argument("--runs", type=Path, default=None, help="use this run directory's *.mcap instead")
    parser.add_argument("--tmpdir", default=None, help="where the temp dir of files goes (default: the system's)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args()
    if args.repeats < 1 or args.episodes < 1:
        parser.error("--repeats and --episodes must be at least 1")
    with tempfile.TemporaryDirectory(prefix="report_speed_", dir=args.tmpdir) as tmp:
        tmp = Path(tmp)
        if args.runs is not None:
            files = sorted(args.runs.glob("*.mcap"))
            if not files:
                parser.error(f"no *.mcap files in {args.runs}")
        else:
            (tmp / "run").mkdir()
            files = record_run(tmp / "run", args.connector, args.episodes)
        figures = measure(files, args.repeats, tmp)
    print(json.dumps(figures) if args.json else table(figures))


if __name__ == "__main__":
    main()
