"""The evaluation report: the paper's metric tables (Markdown, CSV, HTML), plots (PNG) and a terminal summary.

Inputs are runs of episodes (``cdp-collect`` runs, policy rollouts, real bags): directories of
``.mcap`` files and rosbag2 bag folders, or one episode. Every episode that is not reported is
listed with the reason (``LeftOut``), and every file used although it was not whole with the
reader's note, in the report and in the terminal. Definitions of the metrics are in
``cdp_data.metrics``; outcomes and phases follow the robot's settings (``cdp_data.robot``), as
``cdp-segment``'s labels do.
"""

from __future__ import annotations

import csv
import html
import io
import json
import math
import re
import shlex
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from cdp_data import paper_reference
from cdp_data.bags import episode_paths, is_bag
from cdp_data.collect import INDEX_NAME
from cdp_data.errors import EpisodeFileError
from cdp_data.mcap_reader import Episode, read_episode
from cdp_data.mcap_writer import PARTIAL_SUFFIX
from cdp_data.metrics import (
    OUTCOMES,
    EpisodeMetrics,
    GroupMetrics,
    Sidecar,
    Stat,
    episode_metrics,
    group_metrics,
    summarize,
)
from cdp_data.paper_reference import PaperRow
from cdp_data.robot import DEFAULT_SETTINGS, RobotSettings
from cdp_data.segment import PhaseLabels, UnsegmentableEpisode
from cdp_sim.config import POLICY_RATE_HZ

REQUIRED_STREAMS = ("wrench", "tcp_pose")  # what the metrics read; a bag without a camera still reports
PHASE_COLORS = {"approach": "#4c78a8", "alignment": "#f58518", "insertion": "#54a24b"}
UNLABELLED = "unlabelled"
_OTHER_COLORS = ("#b279a2", "#e45756", "#72b7b2", "#9d755d", "#eeca3b")
_OUTCOME_MARKERS = {"success": ("o", "C2"), "failure": ("x", "C3"), "unknown": ("s", "C7")}
_PLOT_POINTS = 3000  # per episode trace: a PNG a thousand pixels wide shows no more
METRIC_COLUMNS = ("S (succ/eps) [95 % CI]", "T̄s [s]", "F̄z (all) [N]", "F̄z (success) [N]", "Fz^max (all) [N]",
                  "Fz^max (success) [N]")


@dataclass(frozen=True)
class RunInput:
    label: str
    path: Path


@dataclass(frozen=True)
class LeftOut:
    what: str  # a file or a run directory
    why: str

    def line(self) -> str:
        return f"left out {self.what}: {self.why}"


@dataclass
class FzTrace:
    t_s: np.ndarray  # from the first wrench stamp
    fz_n: np.ndarray
    phases: list[str] | None  # the phase in effect at each sample, None when the episode has no labels


@dataclass
class EpisodeRecord:
    metrics: EpisodeMetrics
    trace: FzTrace
    rrd: Path | None = None
    recovery: str | None = None  # the reader's note on a file that was not whole but lost no message
    phases: PhaseLabels | None = None  # as cdp-segment labels them; None when the episode never touched the socket

    def note(self) -> str | None:
        return f"used {self.metrics.file}: {self.recovery}" if self.recovery else None


@dataclass(frozen=True)
class ReportOptions:
    group_by: tuple[str, ...] = ("connector", "driver")
    compare: bool = False
    paper_reference: bool = False
    seed: int = 0  # for the jitter of points in distribution plots, so a report is reproducible
    robot: dict = field(default_factory=dict)  # the robot settings the outcomes and phases came from


@dataclass
class ReportFiles:
    markdown: Path
    html: Path
    csvs: list[Path] = field(default_factory=list)
    plots: list[Path] = field(default_factory=list)


# ----------------------------------------------------------------------------- gathering episodes


def find_episodes(run: RunInput) -> tuple[list[Path], list[LeftOut]]:
    """The finished episodes of a run (a directory of ``.mcap`` files and bag folders, or one episode), and
    what in it cannot be reported."""
    if not run.path.exists():
        return [], [LeftOut(str(run.path), "no such file or directory")]
    if not run.path.is_dir() or is_bag(run.path):
        return [run.path], []
    files = episode_paths(run.path)
    left = [LeftOut(str(p), "unfinished recording (.partial: the recorder was interrupted)")
            for p in sorted(run.path.glob(f"*.mcap{PARTIAL_SUFFIX}"))]
    left += [LeftOut(str(run.path / name), f"listed in {INDEX_NAME} but the file is missing")
             for name in _indexed_files(run.path) if not (run.path / name).exists()]
    if not files:
        left.append(LeftOut(str(run.path), "no finished episode files (*.mcap) in the run directory, and no "
                                           "rosbag2 bag folders"))
    return files, left


def _indexed_files(run_dir: Path) -> list[str]:
    try:
        return sorted(r["file"] for r in json.loads((run_dir / INDEX_NAME).read_text())["episodes"])
    except (OSError, ValueError, KeyError, TypeError):
        return []


def phase_labels(episode: Episode, settings: RobotSettings = DEFAULT_SETTINGS,
                 sidecar: dict | None = None) -> PhaseLabels | None:
    """The episode's phases segmented from its force and position streams with the robot's settings, as
    ``cdp-segment`` labels them (so demos, rollouts and real bags are coloured alike, and plots, ``.rrd``
    files and datasets agree); None when the episode cannot be segmented (it never touched the socket)."""
    try:
        return settings.segment(episode, POLICY_RATE_HZ, sidecar).labels
    except UnsegmentableEpisode:
        return None


def episode_phases(episode: Episode, times_ns: np.ndarray, settings: RobotSettings = DEFAULT_SETTINGS,
                   sidecar: dict | None = None) -> list[str] | None:
    """The phase in effect at each of ``times_ns`` (``phase_labels``); None when the episode has none."""
    labels = phase_labels(episode, settings, sidecar)
    return None if labels is None else labels.at(times_ns)


def fz_trace(episode: Episode, settings: RobotSettings = DEFAULT_SETTINGS, sidecar: dict | None = None) -> FzTrace:
    return _trace(episode, phase_labels(episode, settings, sidecar))


def _trace(episode: Episode, phases: PhaseLabels | None) -> FzTrace:
    wrench = episode.series["wrench"]
    stride = max(1, math.ceil(len(wrench.stamps_ns) / _PLOT_POINTS))
    stamps = wrench.stamps_ns[::stride]
    return FzTrace((stamps - wrench.stamps_ns[0]) / 1e9, wrench.values[::stride, 2].copy(),
                   None if phases is None else phases.at(stamps))


def load_episode(path: Path, run: str, sidecar: Sidecar,
                 settings: RobotSettings = DEFAULT_SETTINGS) -> tuple[Episode, EpisodeRecord]:
    """Read one episode and compute its metrics; ``EpisodeFileError`` says why it cannot be reported.
    A file that was not whole is used, with the reader's note, exactly when no recorded message is
    missing (as ``cdp-segment`` does)."""
    episode = read_episode(path, settings.topic_map, required=REQUIRED_STREAMS)
    if episode.cut_short:
        raise EpisodeFileError(path, f"{episode.recovery}; an episode cut short would bias the metrics")
    facts = sidecar.for_file(path.name)
    metrics = episode_metrics(episode, run, facts, settings.outcome)
    phases = phase_labels(episode, settings, facts)
    return episode, EpisodeRecord(metrics, _trace(episode, phases), recovery=episode.recovery, phases=phases)


# ----------------------------------------------------------------------------- tables


@dataclass
class Table:
    title: str
    header: list[str]
    rows: list[list[str]]
    note: str = ""
    links: dict[int, list[str]] = field(default_factory=dict)  # column -> each row's link target ("" for none)

    def _href(self, row: int, column: int) -> str:
        return self.links[column][row] if column in self.links else ""

    def to_markdown(self) -> str:
        lines = [f"### {self.title}", "", "| " + " | ".join(self.header) + " |",
                 "|" + "|".join("---" for _ in self.header) + "|"]
        for i, row in enumerate(self.rows):
            cells = [c.replace("|", "\\|") for c in row]
            cells = [f"[{c}]({href})" if (href := self._href(i, j)) else c for j, c in enumerate(cells)]
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines + ([""] + [self.note] if self.note else []) + [""])

    def to_html(self) -> str:
        head = "".join(f"<th>{html.escape(h)}</th>" for h in self.header)
        cell = lambda i, j, c: (f"<td><a href='{html.escape(href)}'>{html.escape(c)}</a></td>"  # noqa: E731
                                if (href := self._href(i, j)) else f"<td>{html.escape(c)}</td>")
        body = "".join("<tr>" + "".join(cell(i, j, c) for j, c in enumerate(row)) + "</tr>"
                       for i, row in enumerate(self.rows))
        note = f"<p class='note'>{html.escape(self.note)}</p>" if self.note else ""
        return f"<h3>{html.escape(self.title)}</h3><table><tr>{head}</tr>{body}</table>{note}"

    def to_text(self, max_rows: int | None = None) -> str:
        rows = self.rows if max_rows is None else self.rows[:max_rows]
        widths = [max(len(r[i]) for r in [self.header, *rows]) for i in range(len(self.header))]
        lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in [self.header, *rows]]
        lines.insert(1, "-" * len(lines[0]))
        if max_rows is not None and len(self.rows) > max_rows:
            lines.append(f"... {len(self.rows) - max_rows} more rows in report.md")
        return "\n".join(lines)

    def to_csv(self) -> str:
        buf = io.StringIO()
        writer = csv.writer(buf)
        writer.writerow(self.header)
        writer.writerows(self.rows)
        return buf.getvalue()


def format_stat(stat: Stat, digits: int) -> str:
    if stat.n == 0:
        return "–"
    if math.isnan(stat.std):
        return f"{stat.mean:.{digits}f}"
    return f"{stat.mean:.{digits}f} ± {stat.std:.{digits}f}"


def format_rate(g: GroupMetrics, interval: tuple[float, float] | None = None) -> str:
    """The success rate, its count and its 95 % interval: ``interval``, or the Wilson interval over the episodes."""
    if not g.judged:
        return f"– (0/0, {g.unknown} unknown)"
    unknown = f", {g.unknown} unknown" if g.unknown else ""
    low, high = interval or wilson_interval(g.successes, g.judged)
    return f"{g.success_rate:.3f} ({g.successes}/{g.judged}{unknown}) [{low:.2f}, {high:.2f}]"


def metric_cells(g: GroupMetrics, interval: tuple[float, float] | None = None) -> list[str]:
    return [format_rate(g, interval), format_stat(g.completion_time_s, 2), format_stat(g.mean_fz_all_n, 3),
            format_stat(g.mean_fz_success_n, 3), format_stat(g.peak_fz_all_n, 3), format_stat(g.peak_fz_success_n, 3)]


def format_terminations(g: GroupMetrics) -> str:
    return ", ".join(f"{reason} {n}" for reason, n in g.terminations.items())


def group_table(groups: Sequence[GroupMetrics], overall: GroupMetrics, by: Sequence[str]) -> Table:
    """The paper's Table I/II layout, one row per group and an overall row."""
    rows = [[*g.key, *metric_cells(g), format_terminations(g)] for g in groups]
    rows.append(["overall", *[""] * (len(by) - 1), *metric_cells(overall), format_terminations(overall)])
    return Table(f"Results by {' × '.join(by)}", [*by, *METRIC_COLUMNS, "terminations"], rows,
                 "Mean ± sample std over episodes; T̄s and the (success) columns over successful episodes only.")


def _paper_value(row: PaperRow, metric: str) -> str:
    value = getattr(row, metric)  # shown as printed in the paper, at its precision
    if value is None:
        return "–"
    std = row.std.get(metric)
    return f"{value}" if std is None else f"{value} ± {std}"


def paper_cells(row: PaperRow) -> list[str]:
    return [_paper_value(row, m) for m in paper_reference.METRICS]


def paper_rows_for(connectors: Sequence[str]) -> list[PaperRow]:
    """The paper's rows for these connectors, and its overall rows when any connector is in-domain."""
    rows = [r for c in connectors for r in paper_reference.rows_for(c)]
    if set(connectors) & set(paper_reference.connectors_of("in")):
        rows += paper_reference.rows_for(None)
    return rows


def paper_table(connectors: Sequence[str]) -> Table:
    rows = [[r.label, r.connector or "in-domain, overall", *paper_cells(r)] for r in paper_rows_for(connectors)]
    return Table("The paper's results for these connectors (reference)", ["source", "connector", *METRIC_COLUMNS],
                 rows, "Real-robot numbers from the paper (50 episodes per connector); see cdp_data.paper_reference.")


def comparison_groups(records: Sequence[EpisodeRecord], runs: Sequence[RunInput]) -> list[GroupMetrics]:
    """Groups keyed (connector, run): per run in the runs' order, its connectors, then all of them together."""
    metrics = [r.metrics for r in records]
    order = {run.label: i for i, run in enumerate(runs)}
    overall = [summarize(("all connectors", run.label), [m for m in metrics if m.run == run.label])
               for run in runs if any(m.run == run.label for m in metrics)]
    return sorted(group_metrics(metrics, ("connector", "run")) + overall,
                  key=lambda g: (order.get(g.key[1], 0), g.key[0] == "all connectors", g.key[0]))


def comparison_tables(groups: Sequence[GroupMetrics], runs: Sequence[RunInput], with_paper: bool) -> list[Table]:
    """Runs side by side: the ablation layout (a block of connectors per run), and S per connector × run."""
    rows = [[g.key[1], g.key[0], *metric_cells(g), format_terminations(g)] for g in groups]
    connectors = sorted({g.key[0] for g in groups} - {"all connectors"})
    paper = paper_rows_for(connectors) if with_paper else []
    rows += [[r.label, r.connector or "in-domain, overall", *paper_cells(r), ""] for r in paper]
    note = "The paper's overall rows (Table II) are over its three in-domain connectors only." if paper else ""
    blocks = Table("Runs compared (ablation layout)", ["run", "connector", *METRIC_COLUMNS, "terminations"], rows,
                   note)
    labels = [run.label for run in runs if any(g.key[1] == run.label for g in groups)]
    methods = list(dict.fromkeys(r.label for r in paper))
    matrix = []
    for connector in [*connectors, "all connectors"]:
        cells = {g.key[1]: format_rate(g) for g in groups if g.key[0] == connector}
        refs = {r.label: f"{r.success_rate:.3f}" for r in paper
                if r.connector == connector or (r.connector is None and connector == "all connectors")}
        matrix.append([connector, *[cells.get(label, "–") for label in labels], *[refs.get(m, "") for m in methods]])
    side = Table("Success rate S per connector and run", ["connector", *labels, *methods], matrix, note)
    return [blocks, side]


def episode_table(records: Sequence[EpisodeRecord], out: Path) -> Table:
    """One row per episode; with ``--rrd``, a link to its recording and the command that opens it."""
    rows, rrds = [], []
    for r in records:
        m = r.metrics
        rrd = r.rrd.relative_to(out).as_posix() if r.rrd else ""
        rrds.append(rrd)
        rows.append([m.run, Path(m.file).name, m.connector, m.driver, m.outcome, m.termination_reason,
                     f"{m.completion_time_s:.3f}", f"{m.mean_fz_n:.3f}", f"{m.peak_fz_n:.3f}", m.outcome_source,
                     Path(rrd).name, f"rerun {shlex.quote(rrd)}" if rrd else ""])
    header = ["run", "file", "connector", "driver", "outcome", "termination", "T [s]", "F̄z [N]", "Fz^max [N]",
              "outcome from", "rerun", "open with"]
    note = ("Each recording opens in the Rerun viewer with the command beside it, run in the report's directory "
            "(or with cdp-report --view FILE.rrd): the 3-D replay beside the images, forces and phases."
            if any(rrds) else "")
    return Table("Episodes", header, rows, note, links={header.index("rerun"): rrds})


def _group_csv_row(g: GroupMetrics, by: Sequence[str], key: Sequence[str] | None = None) -> dict:
    row = dict(zip(by, g.key if key is None else key, strict=True))
    row.update(episodes=g.episodes, successes=g.successes, unknown=g.unknown, success_rate=g.success_rate)
    for name in ("completion_time_s", "mean_fz_all_n", "mean_fz_success_n", "peak_fz_all_n", "peak_fz_success_n"):
        stat: Stat = getattr(g, name)
        row.update({f"{name}_mean": stat.mean, f"{name}_std": stat.std, f"{name}_n": stat.n})
    row["terminations"] = ";".join(f"{k}:{v}" for k, v in g.terminations.items())
    return row


def write_csv(path: Path, rows: Sequence[dict]) -> Path:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else [])
        writer.writeheader()
        writer.writerows(rows)
    return path


# ----------------------------------------------------------------------------- plots


WILSON_Z = 1.96  # the success-rate whiskers: a 95 % Wilson score interval
_LABEL_CHARS = 24  # a tick label's line, before it wraps


def wilson_interval(successes: int, n: int, z: float = WILSON_Z) -> tuple[float, float]:
    """The Wilson score interval of a success rate (sound at 0/n and n/n, unlike the normal approximation)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def wrapped(label: str, width: int = _LABEL_CHARS) -> str:
    """A long label on lines of about ``width`` characters, broken after ``/``, ``_``, ``:`` or a space."""
    lines, line = [], ""
    for token in re.findall(r"[^/_: ]+[/_: ]*|[/_: ]+", label):
        if line and len(line) + len(token.rstrip()) > width:
            lines.append(line.rstrip())
            line = ""
        line += token
    return "\n".join([*lines, line.rstrip()])


def _figure(width_in: float, height_in: float) -> Figure:
    # Constrained layout keeps tick labels and legends placed "outside" inside the canvas, beside the axes.
    return Figure(figsize=(width_in, height_in), dpi=110, layout="constrained")


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, bbox_inches="tight", pad_inches=0.1)  # nothing drawn past the canvas is cut off
    return path


def _phase_color(phase: str, known: dict[str, str]) -> str:
    if phase not in known:
        known[phase] = _OTHER_COLORS[(len(known) - len(PHASE_COLORS)) % len(_OTHER_COLORS)]
    return known[phase]


def plot_fz_traces(records: Sequence[EpisodeRecord], title: str, path: Path) -> Path:
    """Fz over time of each episode, coloured by phase; failed episodes dashed; the legend beside the axes."""
    fig = _figure(10, 4)
    ax = fig.add_subplot()
    colors = dict(PHASE_COLORS)
    segments: dict[tuple[str, bool], list[np.ndarray]] = {}
    for r in records:
        t = r.trace
        points = np.column_stack([t.t_s, t.fz_n])
        if len(points) < 2:
            continue
        phases = np.array(t.phases if t.phases is not None else [UNLABELLED] * len(points))
        pairs = np.stack([points[:-1], points[1:]], axis=1)
        for phase in dict.fromkeys(phases[:-1]):
            segments.setdefault((str(phase), r.metrics.success), []).append(pairs[phases[:-1] == phase])
    for (phase, success), parts in segments.items():
        color = "#7f7f7f" if phase == UNLABELLED else _phase_color(phase, colors)
        ax.add_collection(LineCollection(np.concatenate(parts), colors=color, linewidths=0.8,
                                         linestyles="solid" if success else "dashed", alpha=0.8))
    ax.autoscale()
    ax.set_xlabel("time since episode start [s]")
    ax.set_ylabel("Fz [N]  (+ = plug pushed up)")
    ax.set_title(f"{wrapped(title, 70)} — {len(records)} episodes")
    shown = dict.fromkeys(p for p, _ in segments)
    handles = [Line2D([], [], color="#7f7f7f" if p == UNLABELLED else colors[p], label=p) for p in shown]
    if any(not s for _, s in segments):
        handles.append(Line2D([], [], color="black", linestyle="dashed", label="failed episode"))
    if handles:
        fig.legend(handles=handles, loc="outside right upper", fontsize=8, title="phase", title_fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_success_rates(groups: Sequence[GroupMetrics], path: Path, paper: Sequence[PaperRow] = ()) -> Path:
    """Grouped bars: the first key (connector) on x, one bar per rest of the key, each with its 95 % Wilson
    interval and k/n; paper rows hatched (their episode counts are not per bar); the legend under the axes."""
    xs = list(dict.fromkeys(g.key[0] for g in groups))
    series = list(dict.fromkeys(" / ".join(g.key[1:]) or "all" for g in groups))
    methods = list(dict.fromkeys(r.label for r in paper if r.connector in xs))
    n = len(series) + len(methods)
    width = 0.8 / max(n, 1)
    fig = _figure(max(6.0, 0.55 * len(xs) * max(n, 1) + 2), 4.5)
    ax = fig.add_subplot()
    cmap = [f"C{i % 10}" for i in range(n)]
    for j, name in enumerate(series):
        for g in groups:
            if (" / ".join(g.key[1:]) or "all") != name or not g.judged:
                continue
            x = xs.index(g.key[0]) - 0.4 + width * (j + 0.5)
            low, high = wilson_interval(g.successes, g.judged)
            ax.bar(x, g.success_rate, width, color=cmap[j])
            ax.errorbar(x, g.success_rate, yerr=[[g.success_rate - low], [high - g.success_rate]], fmt="none",
                        ecolor="black", elinewidth=0.8, capsize=2)
            ax.text(x, high + 0.01, f"{g.successes}/{g.judged}", ha="center", va="bottom", fontsize=7)
    for k, label in enumerate(methods):
        for r in paper:
            if r.label == label and r.connector in xs:
                x = xs.index(r.connector) - 0.4 + width * (len(series) + k + 0.5)
                ax.bar(x, r.success_rate, width, color="white", edgecolor=cmap[len(series) + k], hatch="//")
    ax.set_xticks(range(len(xs)), [wrapped(x) for x in xs], fontsize=8)
    ax.set_ylim(0, 1.12)
    ax.set_ylabel("success rate S")
    ax.set_title("success rate; whiskers: 95 % Wilson interval", fontsize=10)
    handles = [Patch(color=cmap[j], label=s) for j, s in enumerate(series)]
    handles += [Patch(facecolor="white", edgecolor=cmap[len(series) + k], hatch="//", label=m)
                for k, m in enumerate(methods)]
    fig.legend(handles=handles, fontsize=7, loc="outside lower center", ncols=min(len(handles), 2))
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def plot_peak_distribution(records: Sequence[EpisodeRecord], by: Sequence[str], path: Path, seed: int) -> Path:
    """Fz^max per episode, a box per group with the episodes as points (o success, x failure, ▪ unknown)."""
    keys = sorted({r.metrics.key(by) for r in records})
    rng = np.random.default_rng(seed)
    fig = _figure(max(6.0, 1.6 * len(keys) + 1.5), 5)
    ax = fig.add_subplot()
    data = [[r.metrics.peak_fz_n for r in records if r.metrics.key(by) == k] for k in keys]
    ax.boxplot(data, positions=range(len(keys)), widths=0.5, showfliers=False)
    for i, k in enumerate(keys):
        members = [r.metrics for r in records if r.metrics.key(by) == k]
        jitter = rng.uniform(-0.15, 0.15, len(members))
        for m, dx in zip(members, jitter, strict=True):
            marker, color = _OUTCOME_MARKERS[m.outcome]
            ax.plot(i + dx, m.peak_fz_n, marker, color=color, ms=4, alpha=0.7)
    ax.set_xticks(range(len(keys)), [wrapped(" / ".join(k)) for k in keys], fontsize=8)
    ax.set_ylabel("Fz^max [N]")
    ax.set_title("peak vertical force per episode")
    shown = dict.fromkeys(r.metrics.outcome for r in records)
    fig.legend(handles=[Line2D([], [], marker=_OUTCOME_MARKERS[o][0], ls="", color=_OUTCOME_MARKERS[o][1], label=o)
                        for o in OUTCOMES if o in shown], fontsize=8, loc="outside lower center", ncols=3)
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def _slug(key: Sequence[str]) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", "__".join(key)).strip("_") or "all"


# ----------------------------------------------------------------------------- the report


@dataclass
class ReportContent:
    """Everything the report shows, computed once for the files and the terminal summary."""

    runs: list[RunInput]
    records: list[EpisodeRecord]
    left_out: list[LeftOut]
    options: ReportOptions
    groups: list[GroupMetrics]
    overall: GroupMetrics
    comparison: list[GroupMetrics]  # keyed (connector, run); empty unless comparing
    tables: list[Table]


def build_content(runs: Sequence[RunInput], records: Sequence[EpisodeRecord], left_out: Sequence[LeftOut],
                  options: ReportOptions) -> ReportContent:
    metrics = [r.metrics for r in records]
    groups = group_metrics(metrics, options.group_by)
    overall = summarize(("overall",), metrics)
    tables = [group_table(groups, overall, options.group_by)]
    comparison = comparison_groups(records, runs) if options.compare else []
    if options.compare:
        tables += comparison_tables(comparison, runs, options.paper_reference)
    elif options.paper_reference:
        tables.append(paper_table(sorted({m.connector for m in metrics})))
    return ReportContent(list(runs), list(records), list(left_out), options, groups, overall, comparison, tables)


def write_report(content: ReportContent, out: Path) -> ReportFiles:
    """Write report.md, report.html, the CSVs, the plots (under ``plots/``) and report_options.json into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    plots_dir = out / "plots"
    plots_dir.mkdir(exist_ok=True)
    opts = content.options
    files = ReportFiles(out / "report.md", out / "report.html")
    files.csvs.append(write_csv(out / "groups.csv", [_group_csv_row(g, opts.group_by) for g in content.groups]
                                + [_group_csv_row(content.overall, opts.group_by,
                                                  ["overall"] + ["all"] * (len(opts.group_by) - 1))]))
    files.csvs.append(write_csv(out / "episodes.csv", [vars(r.metrics) | {"rrd": str(r.rrd or "")}
                                                       for r in content.records]))
    if opts.compare:
        files.csvs.append(write_csv(out / "comparison.csv", [_group_csv_row(g, ("connector", "run"))
                                                             for g in content.comparison]))
    record = {"runs": [{"label": r.label, "path": str(r.path)} for r in content.runs], **asdict(opts)}
    (out / "report_options.json").write_text(json.dumps(record, indent=1) + "\n")  # the record of this report
    files.plots += _write_plots(content, plots_dir)
    episodes = episode_table(content.records, out)
    files.markdown.write_text(_markdown(content, episodes, files, out))
    files.html.write_text(_html(content, episodes, files, out))
    return files


def _write_plots(content: ReportContent, plots_dir: Path) -> list[Path]:
    opts = content.options
    by = ("connector", "run") if opts.compare else opts.group_by
    groups = [g for g in content.comparison if g.key[0] != "all connectors"] if opts.compare else content.groups
    paper = paper_rows_for(sorted({g.key[0] for g in groups})) if opts.paper_reference else []
    plots = [plot_success_rates(groups, plots_dir / "success_rate.png", paper),
             plot_peak_distribution(content.records, by, plots_dir / "fz_max.png", opts.seed)]
    for key in sorted({r.metrics.key(by) for r in content.records}):
        members = [r for r in content.records if r.metrics.key(by) == key]
        plots.append(plot_fz_traces(members, " / ".join(key), plots_dir / f"fz_{_slug(key)}.png"))
    return plots


def _inputs_lines(content: ReportContent) -> list[str]:
    counts = {run.label: sum(r.metrics.run == run.label for r in content.records) for run in content.runs}
    return [f"{run.label}: {run.path} ({counts[run.label]} episodes reported)" for run in content.runs]


def _markdown(content: ReportContent, episodes: Table, files: ReportFiles, out: Path) -> str:
    parts = ["# Evaluation report", "", "Runs:", "", *[f"- {line}" for line in _inputs_lines(content)], "",
             f"{len(content.records)} episodes reported, {len(content.left_out)} left out.", ""]
    parts += ["## Left out", ""] + ([f"- {item.line()}" for item in content.left_out] or ["- nothing"]) + [""]
    notes = [note for r in content.records if (note := r.note())]
    if notes:
        parts += ["## Recovered files", ""] + [f"- {note}" for note in notes] + [""]
    parts += ["## Metrics", ""] + [t.to_markdown() for t in content.tables]
    parts += ["## Plots", ""] + [f"![{p.stem}]({p.relative_to(out)})" for p in files.plots] + [""]
    parts += ["## Definitions", "", DEFINITIONS, "", episodes.to_markdown()]
    return "\n".join(parts)


DEFINITIONS = ("Fz is the recorded wrench z force, tared at episode start, + when the plug is pushed up. "
               "Window: the whole episode, first to last wrench stamp. F̄z: trapezoid integral of Fz over time "
               "divided by the duration. Fz^max: largest Fz sample. T̄s: first wrench stamp to success, over "
               "successful episodes. S = N_succ / N_eps over episodes of known outcome. Outcome from the "
               "episode's metadata, else the episodes.toml beside it, else its outcome topic, else a mated height "
               "(the episode's, the episodes.toml's or the robot settings'), else unknown. See cdp_data/metrics.py.")

_CSS = ("body{font-family:sans-serif;margin:2em;max-width:1400px}table{border-collapse:collapse;margin:0.5em 0}"
        "td,th{border:1px solid #ccc;padding:2px 8px;font-size:13px;text-align:right}"
        "td:first-child,th:first-child{text-align:left}.note{color:#555;font-size:12px}"
        "img{max-width:100%;border:1px solid #eee;margin:4px}.left li{color:#a33}")


def _html(content: ReportContent, episodes: Table, files: ReportFiles, out: Path) -> str:
    esc = html.escape
    left = "".join(f"<li>{esc(item.line())}</li>" for item in content.left_out) or "<li>nothing</li>"
    notes = "".join(f"<li>{esc(note)}</li>" for r in content.records if (note := r.note()))
    recovered = f"<h2>Recovered files</h2><ul>{notes}</ul>" if notes else ""
    plots = "".join(f"<figure><img src='{esc(p.relative_to(out).as_posix())}' alt='{esc(p.stem)}'></figure>"
                    for p in files.plots)
    inputs = "".join(f"<li>{esc(line)}</li>" for line in _inputs_lines(content))
    return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>contactdp evaluation report</title>"
            f"<style>{_CSS}</style></head><body><h1>Evaluation report</h1><ul>{inputs}</ul>"
            f"<p>{len(content.records)} episodes reported, {len(content.left_out)} left out.</p>"
            f"<h2>Left out</h2><ul class='left'>{left}</ul>{recovered}"
            f"<h2>Metrics</h2>{''.join(t.to_html() for t in content.tables)}"
            f"<h2>Plots</h2>{plots}<h2>Definitions</h2><p>{esc(DEFINITIONS)}</p>{episodes.to_html()}"
            "</body></html>\n")


def terminal_summary(content: ReportContent, files: ReportFiles | None = None, max_rows: int = 12,
                     max_left_out: int = 6) -> str:
    """One screen: the main table (trimmed), termination reasons, what was left out, where the files are."""
    runs = len(content.runs)
    lines = [f"{len(content.records)} episodes from {runs} run{'s' * (runs != 1)}, {len(content.left_out)} left out"]
    main = content.tables[0]
    k = len(content.options.group_by)
    keep = [*range(k), k, k + 1, k + 2, k + 4, k + 6]  # keys, S, T̄s, F̄z (all), Fz^max (all), terminations
    compact = Table(main.title, [main.header[i] for i in keep], [[row[i] for i in keep] for row in main.rows])
    lines.append(compact.to_text(max_rows=max_rows + 1))
    if content.options.compare:
        side = content.tables[2]
        runs_only = 1 + sum(not h.startswith("paper ") for h in side.header[1:])
        lines.append(Table(side.title, side.header[:runs_only], [r[:runs_only] for r in side.rows]).to_text()
                     + ("\n(the paper's reference columns are in report.md)" if runs_only < len(side.header) else ""))
    lines += [note for r in content.records if (note := r.note())]
    for item in content.left_out[:max_left_out]:
        lines.append(item.line())
    if len(content.left_out) > max_left_out:
        lines.append(f"... {len(content.left_out) - max_left_out} more left out, listed in report.md")
    if files is not None:
        lines.append(f"report: {files.html}  ({files.markdown.name}, {', '.join(p.name for p in files.csvs)}, "
                     f"{len(files.plots)} plots)")
    return "\n".join(lines)
