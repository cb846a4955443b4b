"""The study's outputs: the paper's four tables with our numbers beside theirs, failure analysis,
plots (through cdp-report), ``summary.json`` and the record of how it was run."""

from __future__ import annotations

import functools
import json
import math
import multiprocessing
from collections import defaultdict
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from cdp_data import paper_reference
from cdp_data.metrics import GroupMetrics, Sidecar, summarize
from cdp_data.report import (
    EpisodeRecord,
    ReportOptions,
    RunInput,
    Table,
    build_content,
    find_episodes,
    format_rate,
    load_episode,
    metric_cells,
    write_report,
)
from cdp_data.segment import UnsegmentableEpisode, segment_episode
from cdp_sim.connectors import load_connector
from cdp_sim.errors import ConfigError

METRIC_HEADERS = ["S (succ/eps)", "T̄s [s]", "F̄z (all) [N]", "F̄z (success) [N]", "Fz^max (all) [N]",
                  "Fz^max (success) [N]"]
LABELS = {"vision": "V", "vision+force": "V+F", "vision+force+tactile": "V+F+T"}
METHOD = {"vision": "Vision-based DP", "vision+force": "V+F", "vision+force+tactile": "ContactDP"}
ZEROED = {"force": "wrench", "tactile": "tactile change"}
IN_SOCKET_MM = 1.0  # a failed plug deeper than this jammed in the socket; shallower, it stalled on the face


def _paper_cells(row: paper_reference.PaperRow) -> list[str]:
    cells = [f"{row.success_rate:.3f}"]
    for metric in paper_reference.METRICS[1:]:
        value = getattr(row, metric)
        std = row.std.get(metric)
        cells.append("" if value is None else f"{value:.2f}" + (f" ± {std:.2f}" if std is not None else ""))
    return cells


class _Runs:
    """Episode records (metrics, Fz trace) of every evaluation run of the study, read once, in parallel by
    ``pool`` (decoding an episode's ~12 000 CDR messages takes ~0.3 s, and a study has thousands)."""

    def __init__(self, root: Path, pool: Executor):
        self.root = root
        self.pool = pool
        self.records: dict[str, list[EpisodeRecord]] = {}
        # Failed episodes by (connector, termination, last phase): how deep each one's plug ended (None: unknown).
        self.failures: dict[str, dict[tuple[str, str, str], list[float | None]]] = {}

    def load(self, label: str, run_dir: Path) -> None:
        records, failures = [], defaultdict(list)
        for record, failure, depth in self.pool.map(functools.partial(_read_run_episode, label=label),
                                                    sorted(run_dir.glob("*.mcap")), chunksize=8):
            records.append(record)
            if failure is not None:
                failures[failure].append(depth)
        self.records[label] = records
        self.failures[label] = dict(failures)

    def group(self, label: str, connectors: Sequence[str] | None = None) -> GroupMetrics:
        chosen = [r.metrics for r in self.records[label] if connectors is None or r.metrics.connector in connectors]
        return summarize((label,), chosen)

    def rates(self, label: str, connectors: Sequence[str]) -> dict[str, float | None]:
        """Success rate of a run per connector and over all of them, for summary.json."""
        return ({c: _rate(self.group(label, [c])) for c in connectors}
                | {"overall": _rate(self.group(label, connectors))})

    def rate_rows(self, labels: Sequence[str], connectors: Sequence[str]) -> list[list[str]]:
        """Success of each run per connector, then over all of them."""
        return [[one or "all in-domain", *[format_rate(self.group(label, [one] if one else connectors))
                                           for label in labels]] for one in [*connectors, None]]


def _read_run_episode(path: Path, label: str) -> tuple[EpisodeRecord, tuple[str, str, str] | None, float | None]:
    """An episode's metrics and Fz trace and, if it failed, (connector, termination, last phase) and how deep
    the plug ended."""
    episode, record = load_episode(path, label, Sidecar())
    m = record.metrics
    if m.success:
        return record, None, None
    return record, (m.connector, m.termination_reason, _last_phase(episode)), _final_depth_mm(episode)


def _last_phase(episode) -> str:
    try:
        phases = segment_episode(episode, 10.0).phases
    except (UnsegmentableEpisode, KeyError):
        return "approach (no contact)"
    return next((p for p in reversed(phases) if p not in ("success", "failure")), phases[-1])


@functools.cache
def _mating_depth_mm(connector: str) -> float:
    return load_connector(connector).mating_depth_mm


def _final_depth_mm(episode) -> float | None:
    """How far the plug had entered the socket when the episode ended, from the recorded mated height
    (sim logs; approximate by the plug's tilt): ~0 on the socket face, the mating depth when mated."""
    mated = episode.metadata.get("mated_tcp_z_m")
    if mated is None or "tcp_pose" not in episode.series:
        return None
    try:
        mating_depth_mm = _mating_depth_mm(episode.metadata["connector"])
    except (ConfigError, KeyError):
        return None
    return mating_depth_mm - (float(episode.series["tcp_pose"].values[-1, 2]) - float(mated)) * 1000.0


def _rate(g: GroupMetrics) -> float | None:
    return None if math.isnan(g.success_rate) else round(g.success_rate, 4)


def write_results(root: Path, results: Path, cfg, wall_s: dict, environment: dict,
                  log: Callable[[str], None] = print, state_facts: dict | None = None) -> dict:
    from cdp_train.study import (
        ABLATIONS,
        CONTACTDP,
        DAGGER_POLICIES,
        IN_DOMAIN,
        OUT_OF_DOMAIN,
        PAPER_ACTION_STEPS,
        POLICIES,
        dagger_work,
    )

    results.mkdir(parents=True, exist_ok=True)
    state_facts = state_facts or {}
    # Spawned, not forked: the study process has run torch, whose thread pools a fork would inherit.
    with ProcessPoolExecutor(max_workers=cfg.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        runs = _Runs(root, pool)
        for name in POLICIES:
            runs.load(f"eval/{name}", root / "eval" / name)
        for name in ("vision", CONTACTDP):
            runs.load(f"zero_shot/{name}", root / "zero_shot" / name)
        runs.load("finetune", root / "finetune" / "eval")
        ablations = {}  # stage -> (policy, the input zeroed, run label), for the ablations that were run
        for stage, (name, zeroed) in ABLATIONS.items():
            label = f"ablation/{name}_zero_{zeroed}"
            if (root / label).is_dir():
                ablations[stage] = (name, zeroed, label)
                runs.load(label, root / label)
        replanned = [name for name in POLICIES if (root / "replanning" / name).is_dir()]
        for name in replanned:
            runs.load(f"replanning/{name}", root / "replanning" / name)
        dagger_rounds = {}  # policy -> the run label of each DAgger round evaluated, in order
        for name in DAGGER_POLICIES:
            for round_ in range(1, cfg.dagger_rounds + 1):
                work = dagger_work(root, name, round_)
                if not (work / "eval").is_dir():
                    break
                label = str(work.relative_to(root))
                runs.load(label, work / "eval")
                dagger_rounds.setdefault(name, []).append(label)

    tables: list[tuple[str, Table]] = []
    # Table I (the paper's tab:comparison): overall in-domain.
    rows = []
    for name in POLICIES:
        rows.append([f"ours: {METHOD[name]}", *metric_cells(runs.group(f"eval/{name}", IN_DOMAIN))])
    for row in paper_reference.rows_for(None):
        rows.append([f"paper: {row.method}", *_paper_cells(row)])
    title = f"Table I — overall in-domain performance ({cfg.eval_episodes} episodes per connector)"
    tables.append(("table1_overall", Table(title,
                                            ["method", *METRIC_HEADERS], rows)))
    # The modality ablation, per connector.
    rows = []
    for name, modalities in POLICIES.items():
        for connector in IN_DOMAIN:
            g = runs.group(f"eval/{name}", [connector])
            paper = [r for r in paper_reference.rows_for(connector) if r.table == "I" and r.method == LABELS[name]]
            marks = ["✓" if m in modalities else "✗" for m in ("vision", "force", "tactile")]
            rows.append([connector, *marks, *metric_cells(g), f"{paper[0].success_rate:.3f}" if paper else ""])
    tables.append(("table2_ablation", Table("Modality ablation per connector (paper's Table I layout)",
                                             ["connector", "vision", "force", "tactile", *METRIC_HEADERS,
                                              "paper S"], rows)))
    # Zero-shot success.
    rows = []
    for connector in OUT_OF_DOMAIN:
        cells = [connector]
        for name in ("vision", CONTACTDP):
            cells.append(format_rate(runs.group(f"zero_shot/{name}", [connector])))
        for method in ("Vision-based DP", "ContactDP"):
            paper = [r for r in paper_reference.rows_for(connector) if r.table == "IV" and r.method == method]
            cells.append(f"{paper[0].success_rate:.3f}" if paper else "")
        rows.append(cells)
    tables.append(("table3_zero_shot", Table("Zero-shot success on unseen connectors",
                                              ["connector", "ours: vision DP", "ours: ContactDP",
                                               "paper: vision DP", "paper: ContactDP"], rows)))
    # Fine-tuning on the unseen connector.
    connector = cfg.finetune_connector
    before = runs.group(f"zero_shot/{CONTACTDP}", [connector])
    after = runs.group("finetune", [connector])
    rows = [["ours: 0 demos", *metric_cells(before)], [f"ours: {cfg.finetune_demos} demos", *metric_cells(after)]]
    rows += [[f"paper: {r.method.split(', ')[1]}", *_paper_cells(r)] for r in paper_reference.rows_for(connector)
             if r.table == "III"]
    tables.append(("table4_finetune", Table(f"{connector}: zero-shot and after fine-tuning ContactDP",
                                             ["demos", *METRIC_HEADERS], rows)))
    for stage, (name, zeroed, label) in ablations.items():
        rows = runs.rate_rows([f"eval/{name}", label], IN_DOMAIN)
        change = state_facts.get(stage, {}).get("action_change", {})
        note = ""
        if change.get("relative_change_in_contact") is not None:
            overall, in_contact = 100 * change["relative_change"], 100 * change["relative_change_in_contact"]
            note = (f"Zeroing the {ZEROED[zeroed]} changes the predicted actions by {overall:.1f} % of their mean "
                    f"magnitude ({in_contact:.1f} % in contact phases)")
        header = ["connector", LABELS[name], f"{LABELS[name]}, {ZEROED[zeroed]} zeroed"]
        tables.append((stage, Table(f"The {LABELS[name]} policy with its {zeroed} input zeroed", header, rows, note)))
    if replanned:
        steps = cfg.action_steps
        header = ["connector"] + [f"{LABELS[n]}, {k} step{'s' * (k > 1)}" for n in replanned
                                  for k in (steps, PAPER_ACTION_STEPS)]
        rows = runs.rate_rows([f"{run}/{n}" for n in replanned for run in ("eval", "replanning")], IN_DOMAIN)
        tables.append(("replanning", Table("Success by steps executed per action chunk before re-planning "
                                           f"(the study's {steps}, the paper's {PAPER_ACTION_STEPS})", header, rows)))
    if dagger_rounds:
        header = ["connector"] + [column for n, labels in dagger_rounds.items()
                                  for column in [LABELS[n], *(f"{LABELS[n]}, DAgger round {r}"
                                                              for r in range(1, len(labels) + 1))]]
        rows = runs.rate_rows([label for n, labels in dagger_rounds.items() for label in [f"eval/{n}", *labels]],
                              IN_DOMAIN)
        facts = state_facts.get("dagger", {})
        # A study from before dagger_rounds kept its one round's facts at the top.
        rolled = {n: [r["rollouts"] for r in facts[n].get("rounds", [facts[n]])] for n in dagger_rounds if n in facts}
        successful = "; ".join(f"{LABELS[n]} " + ", ".join(f"{r['successes']}/{r['episodes']}" for r in rounds)
                               for n, rounds in rolled.items())
        note = (f"Each round: {cfg.dagger_rollouts} rollouts per connector of each policy (successful, by round: "
                f"{successful}), labelled by the scripted expert, then {cfg.dagger_epochs} more epochs from the "
                "previous round's weights on the demos and every round's rollouts so far, failures included")
        if cfg.dagger_interim_eval_episodes and cfg.dagger_rounds > 1:
            note += (f"; the rounds before the last are evaluated on {cfg.dagger_interim_eval_episodes} episodes "
                     f"per connector, the last on {cfg.eval_episodes}")
        tables.append(("dagger", Table("Success before and after each round of DAgger", header, rows, note)))
    # Where and why episodes failed.
    rows = []
    for label, failures in runs.failures.items():
        for (conn, reason, phase), depths in sorted(failures.items()):
            known = [d for d in depths if d is not None]
            rows.append([label, conn, reason, phase, str(len(depths)),
                         str(sum(d > IN_SOCKET_MM for d in known)) if known else "",
                         f"{float(np.median(known)):.1f}" if known else ""])
    tables.append(("failures", Table(
        "Failed episodes: termination reason, the last phase reached, and where the plug stopped",
        ["run", "connector", "termination", "last phase", "episodes", f"stopped in the socket (> {IN_SOCKET_MM:g} mm)",
         "median depth [mm]"], rows,
        "Depth: how far the plug had entered the socket at the end, from the TCP height; ~0 on the socket face.")))

    markdown = [f"# Study results\n\nGenerated by `{environment['command']}`; settings in `run_info.json`.\n"]
    for name, table in tables:
        markdown.append(table.to_markdown())
        (results / f"{name}.csv").write_text(_csv(table))
    (results / "tables.md").write_text("\n\n".join(markdown) + "\n")

    summary = {
        "in_domain": {name: runs.rates(f"eval/{name}", IN_DOMAIN) for name in POLICIES},
        "zero_shot": {c: {"vision": _rate(runs.group("zero_shot/vision", [c])),
                          CONTACTDP: _rate(runs.group(f"zero_shot/{CONTACTDP}", [c]))} for c in OUT_OF_DOMAIN},
        "finetune": {"connector": connector, "demos": cfg.finetune_demos, "before": _rate(before),
                     "after": _rate(after)},
        "wall_time_s": wall_s,
    }
    for stage, (name, zeroed, label) in ablations.items():
        summary[stage] = {name: _rate(runs.group(f"eval/{name}", IN_DOMAIN)),
                          f"{name}, {ZEROED[zeroed]} zeroed": _rate(runs.group(label, IN_DOMAIN)),
                          **state_facts.get(stage, {}).get("action_change", {})}
    if replanned:
        summary["replanning"] = {name: {str(steps): _rate(runs.group(f"eval/{name}", IN_DOMAIN)),
                                        str(PAPER_ACTION_STEPS): _rate(runs.group(f"replanning/{name}", IN_DOMAIN))}
                                 for name in replanned}
    if dagger_rounds:
        summary["dagger"] = {"rollouts_per_connector": cfg.dagger_rollouts, "epochs": cfg.dagger_epochs,
                             **{name: {"eval": runs.rates(f"eval/{name}", IN_DOMAIN),
                                       "rounds": [runs.rates(label, IN_DOMAIN) for label in labels]}
                                for name, labels in dagger_rounds.items()}}
    (results / "summary.json").write_text(json.dumps(summary, indent=2))
    (results / "run_info.json").write_text(json.dumps({"environment": environment, "study": asdict(cfg),
                                                       "seeds": _seeds(cfg), "wall_time_s": wall_s}, indent=2))
    _plots(runs, results / "report", log)
    log(f"results: {results / 'tables.md'}")
    return summary


def _seeds(cfg) -> dict:
    from cdp_train.study import EVAL_SEED, FINETUNE_SEED, dagger_seed

    seeds = {"demos": f"{cfg.seed}..{cfg.seed + cfg.demos_per_connector - 1} per connector",
             "evaluation": f"{EVAL_SEED}..{EVAL_SEED + cfg.eval_episodes - 1} per connector",
             "probes": f"{EVAL_SEED}..{EVAL_SEED + cfg.episodes_per_probe - 1} per connector",
             "finetune_demos": f"{FINETUNE_SEED}..{FINETUNE_SEED + cfg.finetune_demos - 1}",
             "training": cfg.seed}
    if cfg.dagger_rollouts:
        seeds["dagger_rollouts"] = [f"{dagger_seed(r)}..{dagger_seed(r) + cfg.dagger_rollouts - 1} per connector"
                                    for r in range(1, cfg.dagger_rounds + 1)]
    return seeds


def _csv(table: Table) -> str:
    import csv
    import io

    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(table.header)
    writer.writerows(table.rows)
    return buf.getvalue()


def _plots(runs: _Runs, out: Path, log) -> None:
    """cdp-report's comparison of the in-domain runs (success per connector, Fz traces, peaks)."""
    from cdp_train.study import POLICIES

    inputs = [RunInput(LABELS[name], runs.root / "eval" / name) for name in POLICIES]
    left_out = [left for run in inputs for left in find_episodes(run)[1]]
    records = [replace(r, metrics=replace(r.metrics, run=LABELS[name]))
               for name in POLICIES for r in runs.records[f"eval/{name}"]]
    options = ReportOptions(group_by=("connector", "run"), compare=True, paper_reference=True)
    write_report(build_content(inputs, records, left_out, options), out)
    log(f"plots: {out / 'report.html'}")
