"""The study's outputs: the paper's four tables (numbered as in the paper, see cdp_data.paper_reference) with
our numbers beside theirs, the probes' and DAgger's tables, failure analysis, plots (through cdp-report),
``summary.json`` and the record of how it was run."""

from __future__ import annotations

import json
import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, fields, replace
from pathlib import Path

import numpy as np

from cdp_data import paper_reference
from cdp_data.modalities import MODALITY_SETS
from cdp_data.report import (
    METRIC_COLUMNS,
    ReportOptions,
    RunInput,
    Table,
    build_content,
    find_episodes,
    format_rate,
    paper_cells,
    write_report,
)
from cdp_sim.connectors import load_connector
from cdp_train.study.config import StudyConfig
from cdp_train.study.intervals import METHOD as INTERVAL_METHOD
from cdp_train.study.protocol import (
    ABLATIONS,
    CONTACTDP,
    DAGGER_POLICIES,
    FINETUNE_SEED,
    POLICIES,
    SEEDED_STAGES,
    VISION_DP,
    dagger_seed,
    dagger_work,
    for_training_seed,
    training_seed_root,
)
from cdp_train.study.runs import TIP_IN_MM, EvaluationRuns, PooledRate, TipIn

ZEROED = {"force": "wrench", "tactile": "tactile change"}
TIP_IN_FIELDS = [f.name for f in fields(TipIn)]
IN_SOCKET_MM = 1.0  # a failed plug deeper than this jammed in the socket; shallower, it stalled on the face


def _label(policy: str) -> str:
    """The paper's short name of a policy: V, V+F, V+F+T."""
    return MODALITY_SETS[policy].short_label


def _paper_rows(connector: str | None, table: str) -> list[paper_reference.PaperRow]:
    return [r for r in paper_reference.rows_for(connector) if r.table == table]


def _load_runs(root: Path, cfg: StudyConfig, runs: EvaluationRuns, finished: dict[str, list[int]]
               ) -> tuple[dict, list[str], dict]:
    """Every evaluation run of each stage by the training seeds that finished it; returns the input ablations run
    (stage -> (policy, input zeroed, evaluation)), the policies re-planned, and each DAgger policy's evaluated
    rounds in order."""
    def load(stage: str, evaluation: str, inside: str = "") -> None:
        for seed in finished[stage]:
            runs.load(evaluation, seed, training_seed_root(root, seed) / evaluation / inside)

    for name in POLICIES:
        load("eval", f"eval/{name}")
    for name in (VISION_DP, CONTACTDP):
        load("zero_shot", f"zero_shot/{name}")
    load("finetune", "finetune", "eval")
    ablations = {}
    for stage, (name, zeroed) in ABLATIONS.items():
        if finished[stage]:
            ablations[stage] = (name, zeroed, f"ablation/{name}_zero_{zeroed}")
            load(stage, ablations[stage][2])
    replanned = list(POLICIES) if finished["replanning"] else []
    for name in replanned:
        load("replanning", f"replanning/{name}")
    dagger_rounds = {}
    if finished["dagger"] and cfg.dagger_rollouts:  # a finished DAgger stage has every round
        for name in DAGGER_POLICIES:
            dagger_rounds[name] = [dagger_work(Path(), name, r).as_posix() for r in range(1, cfg.dagger_rounds + 1)]
            for evaluation in dagger_rounds[name]:
                load("dagger", evaluation, "eval")
    return ablations, replanned, dagger_rounds


def _paper_tables(runs: EvaluationRuns, cfg: StudyConfig) -> list[tuple[str, Table]]:
    in_domain = cfg.in_domain_connectors
    # Table I (tab:grasp_results): the modality ablation, per connector.
    rows = []
    for name, modalities in POLICIES.items():
        for connector in in_domain:
            paper = [r for r in _paper_rows(connector, "I") if r.method == _label(name)]
            marks = ["✓" if m in modalities else "✗" for m in POLICIES[CONTACTDP]]
            rows.append([connector, *marks, *runs.cells(f"eval/{name}", [connector]),
                         f"{paper[0].success_rate:.3f}" if paper else ""])
    ablation = Table("Table I — the modality ablation per connector",
                     ["connector", *POLICIES[CONTACTDP], *METRIC_COLUMNS, "paper S"], rows)
    # Table II (tab:comparison): overall in-domain.
    rows = [[f"ours: {MODALITY_SETS[name].method}", *runs.cells(f"eval/{name}", in_domain)]
            for name in POLICIES]
    rows += [[f"paper: {row.method}", *paper_cells(row)] for row in _paper_rows(None, "II")]
    overall = Table(f"Table II — overall in-domain performance ({cfg.eval_episodes} episodes per connector)",
                    ["method", *METRIC_COLUMNS], rows)
    tables = [("table1_ablation", ablation), ("table2_overall", overall)]
    if f"zero_shot/{CONTACTDP}" not in runs:
        return tables
    # Table III (tab:unseen_white): fine-tuning on the unseen connector.
    connector = cfg.finetune_connector
    rows = [["ours: 0 demos", *runs.cells(f"zero_shot/{CONTACTDP}", [connector])],
            [f"ours: {cfg.finetune_demos} demos", *runs.cells("finetune", [connector])]]
    rows += [[f"paper: {r.method.split(', ')[1]}", *paper_cells(r)] for r in _paper_rows(connector, "III")]
    finetune = Table(f"Table III — {connector}: zero-shot and after fine-tuning {MODALITY_SETS[CONTACTDP].method}",
                     ["demos", *METRIC_COLUMNS], rows)
    # Table IV (tab:success_rates): zero-shot success.
    rows = []
    for connector in cfg.out_of_domain_connectors:
        cells = [connector, *(runs.rate_cell(f"zero_shot/{name}", [connector]) for name in (VISION_DP, CONTACTDP))]
        for name in (VISION_DP, CONTACTDP):
            paper = [r for r in _paper_rows(connector, "IV") if r.method == MODALITY_SETS[name].method]
            cells.append(f"{paper[0].success_rate:.3f}" if paper else "")
        rows.append(cells)
    zero_shot = Table("Table IV — zero-shot success on unseen connectors",
                      ["connector", "ours: vision DP", "ours: ContactDP", "paper: vision DP", "paper: ContactDP"], rows)
    return [*tables, *([("table3_finetune", finetune)] if "finetune" in runs else []),
            ("table4_zero_shot", zero_shot)]


def _action_change(state_facts: dict, stage: str, seeds: list[int]) -> dict:
    """How much an input ablation's zeroing changes the policy's actions, averaged over its training seeds."""
    changes = [state_facts[for_training_seed(stage, seed)]["action_change"] for seed in seeds]
    if not changes:
        return {}

    def mean(key: str) -> float | None:
        values = [change[key] for change in changes if change[key] is not None]
        return float(np.mean(values)) if values else None

    return {"relative_change": mean("relative_change"), "relative_change_in_contact":
            mean("relative_change_in_contact"), "windows": changes[0]["windows"]}


def _dagger_rollouts(state_facts: dict, name: str, seeds: list[int]) -> str:
    """A DAgger policy's successful rollouts by round, every training seed's together."""
    rounds = zip(*(state_facts[for_training_seed("dagger", seed)][name]["rounds"] for seed in seeds), strict=True)
    return ", ".join(f"{sum(r['rollouts']['successes'] for r in by_seed)}/"
                     f"{sum(r['rollouts']['episodes'] for r in by_seed)}" for by_seed in rounds)


def _probe_tables(runs: EvaluationRuns, cfg: StudyConfig, ablations: dict, replanned: list[str],
                  dagger_rounds: dict, state_facts: dict, finished: dict[str, list[int]]) -> list[tuple[str, Table]]:
    in_domain = cfg.in_domain_connectors
    tables = []
    for stage, (name, zeroed, label) in ablations.items():
        rows = runs.rate_rows([f"eval/{name}", label], in_domain)
        change = _action_change(state_facts, stage, finished[stage])
        note = ""
        if change.get("relative_change_in_contact") is not None:
            overall, in_contact = 100 * change["relative_change"], 100 * change["relative_change_in_contact"]
            note = (f"Zeroing the {ZEROED[zeroed]} changes the predicted actions by {overall:.1f} % of their mean "
                    f"magnitude ({in_contact:.1f} % in contact phases)")
        header = ["connector", _label(name), f"{_label(name)}, {ZEROED[zeroed]} zeroed"]
        tables.append((stage, Table(f"The {_label(name)} policy with its {zeroed} input zeroed", header, rows, note)))
    if replanned:
        steps = cfg.action_steps
        header = ["connector"] + [f"{_label(n)}, {k} step{'s' * (k > 1)}" for n in replanned
                                  for k in (steps, cfg.compared_action_steps)]
        rows = runs.rate_rows([f"{run}/{n}" for n in replanned for run in ("eval", "replanning")], in_domain)
        title = (f"Success by steps executed per action chunk before re-planning (the study's {steps}, compared "
                 f"with {cfg.compared_action_steps})")
        tables.append(("replanning", Table(title, header, rows)))
    if dagger_rounds:
        header = ["connector"] + [column for n, labels in dagger_rounds.items()
                                  for column in [_label(n), *(f"{_label(n)}, DAgger round {r}"
                                                              for r in range(1, len(labels) + 1))]]
        rows = runs.rate_rows([label for n, labels in dagger_rounds.items() for label in [f"eval/{n}", *labels]],
                              in_domain)
        successful = "; ".join(f"{_label(n)} {_dagger_rollouts(state_facts, n, finished['dagger'])}"
                               for n in dagger_rounds)
        note = (f"Each round: {cfg.dagger_rollouts} rollouts per connector of each policy (successful, by round: "
                f"{successful}), labelled by the scripted expert, then {cfg.dagger_epochs} more epochs from the "
                "previous round's weights on the demos and every round's rollouts so far, failures included")
        if cfg.dagger_interim_eval_episodes and cfg.dagger_rounds > 1:
            note += (f"; the rounds before the last are evaluated on {cfg.dagger_interim_eval_episodes} episodes "
                     f"per connector, the last on {cfg.eval_episodes}")
        tables.append(("dagger", Table("Success before and after each round of DAgger", header, rows, note)))
    return tables


def _failure_table(runs: EvaluationRuns) -> Table:
    rows = []
    for label, failures in runs.failures.items():
        for (conn, reason, phase), depths in sorted(failures.items()):
            known = [d for d in depths if d is not None]
            rows.append([label, conn, reason, phase, str(len(depths)),
                         str(sum(d > IN_SOCKET_MM for d in known)) if known else "",
                         f"{float(np.median(known)):.1f}" if known else ""])
    return Table("Failed episodes: termination reason, the last phase reached, and where the plug stopped",
                 ["run", "connector", "termination", "last phase", "episodes",
                  f"stopped in the socket (> {IN_SOCKET_MM:g} mm)", "median depth [mm]"], rows,
                 "Depth: how far the plug's tip had entered the socket at the end (the simulator's tip in the "
                 "gripper; a robot's episode: the TCP height); ~0 on the socket face.")


def _median_p90(values: list[float]) -> str:
    return f"{float(np.median(values)):.2f} ({float(np.percentile(values, 90)):.2f})" if values else ""


def _in_hand_shift_table(runs: EvaluationRuns) -> Table:
    rows = [[label, str(len(shifts[True])), _median_p90(shifts[True]), str(len(shifts[False])),
             _median_p90(shifts[False])]
            for label, shifts in runs.in_hand_shifts.items() if shifts[True] or shifts[False]]
    return Table("How far the plug moved in the hand by the episode's end (sim truth): successes against failures",
                 ["run", "successes", "median (90th percentile) shift [mm]", "failures",
                  "median (90th percentile) shift [mm]"], rows,
                 "The plug tip's position in the gripper frame, last step against first: slip along the pads and "
                 "the grasp's elastic shear that a force still holding at the end leaves.")


def _approach_table(runs: EvaluationRuns) -> Table:
    rows = []
    for label, paths in runs.approaches.items():
        touched = [path for path in paths if path is not None]
        if paths:
            rows.append([label, str(len(paths)), str(len(touched)), _median_p90([p.start_mm for p in touched]),
                         _median_p90([p.travel_mm for p in touched]), _median_p90([p.contact_mm for p in touched])])
    return Table("The way down: how far off the socket each episode's hand started and touched down, and how far it "
                 "moved sideways in the air",
                 ["run", "episodes", "touched the socket", "off the socket at the start [mm]",
                  "sideways before contact [mm]", "off the socket at contact [mm]"], rows,
                 "Medians (90th percentiles) over the episodes that touched; distances from the socket's axis "
                 "(sim truth, the grasp's own offset of a few tenths of a mm left out). The scripted demonstrator "
                 "descends straight down: its hand touches down as far off as it started.")


def _tip_in_table(runs: EvaluationRuns) -> Table:
    rows = [[label, outcome, str(len(tips)), *(_median_p90([getattr(t, name) for t in tips]) for name in TIP_IN_FIELDS)]
            for label, by_outcome in runs.tip_ins.items()
            for outcome, tips in (("success", by_outcome[True]), ("failure", by_outcome[False])) if tips]
    return Table("How the tip reached the socket's mouth, and what the hand did after",
                 ["run", "outcome", "episodes with the tip in", "Fz on the face [N]", "tip moved in hand [mm]",
                  "tip off the axis at tip-in [mm]", "hand off the axis at tip-in [mm]",
                  "hand off the axis at the end [mm]", "peak lateral force after tip-in [N]"], rows,
                 f"Medians (90th percentiles), sim truth. Tip in: the tip {TIP_IN_MM:g} mm below the face; on the "
                 "face: from first touch to then. A tip off the axis by more than the clearance at tip-in is caught "
                 "on the mouth's chamfer. The hand's distance from the axis includes the grasp's own offset (a few "
                 "tenths of a mm). A hand that walks off while the walls hold the tip loads the grasp sideways "
                 "until it slips or the lateral-force guard stops the episode.")


def _penetration_table(runs: EvaluationRuns) -> Table:
    rows = []
    for label, by_connector in runs.penetrations.items():
        for connector, depths in sorted(by_connector.items()):
            overall_um, wall_um = (1e6 * np.array(column) for column in zip(*depths, strict=True))
            limit_um = 0.2 * 1e3 * load_connector(connector).clearance_mm
            rows.append([label, connector, str(len(depths)), f"{np.median(overall_um):.1f} / {overall_um.max():.1f}",
                         f"{np.median(wall_um):.1f} / {wall_um.max():.1f}", f"{limit_um:.0f}",
                         str(int((wall_um > limit_um).sum()))])
    return Table("The deepest plug-socket contact of each episode: the simulator's validity under the policies' forces",
                 ["run", "connector", "episodes", "overall µm, median / max", "into the walls µm, median / max",
                  "0.2 × clearance µm", "episodes over it (walls)"], rows,
                 "Overall includes the plug's face pressed onto the socket's top and chamfer, where the clearance "
                 "is not what holds it; through the side walls a too-soft contact would let a misaligned plug in.")


def _rate_tree(runs: EvaluationRuns, cfg: StudyConfig, ablations: dict, replanned: list[str], dagger_rounds: dict,
               state_facts: dict, finished: dict[str, list[int]], wall_s: dict) -> dict:
    """summary.json's sections, each rate a PooledRate."""
    in_domain = cfg.in_domain_connectors
    connector = cfg.finetune_connector
    tree = {"in_domain": {name: runs.rates(f"eval/{name}", in_domain) for name in POLICIES}}
    if f"zero_shot/{CONTACTDP}" in runs:
        tree["zero_shot"] = {c: {name: runs.rate(f"zero_shot/{name}", [c]) for name in (VISION_DP, CONTACTDP)}
                             for c in cfg.out_of_domain_connectors}
    if "finetune" in runs:
        tree["finetune"] = {"connector": connector, "demos": cfg.finetune_demos,
                            "before": runs.rate(f"zero_shot/{CONTACTDP}", [connector]),
                            "after": runs.rate("finetune", [connector])}
    tree["wall_time_s"] = wall_s
    for stage, (name, zeroed, label) in ablations.items():
        tree[stage] = {name: runs.rate(f"eval/{name}", in_domain),
                       f"{name}, {ZEROED[zeroed]} zeroed": runs.rate(label, in_domain),
                       **_action_change(state_facts, stage, finished[stage])}
    if replanned:
        tree["replanning"] = {name: {str(cfg.action_steps): runs.rate(f"eval/{name}", in_domain),
                                     str(cfg.compared_action_steps): runs.rate(f"replanning/{name}", in_domain)}
                              for name in replanned}
    if dagger_rounds:
        tree["dagger"] = {"rollouts_per_connector": cfg.dagger_rollouts, "epochs": cfg.dagger_epochs,
                          **{name: {"eval": runs.rates(f"eval/{name}", in_domain),
                                    "rounds": [runs.rates(label, in_domain) for label in labels]}
                             for name, labels in dagger_rounds.items()}}
    return tree


_LEFT_OUT = object()


def _projected(tree, leaf: Callable[[PooledRate], object], others: bool):
    """``tree`` with each PooledRate replaced by ``leaf`` of it (``_LEFT_OUT``: dropped) and every other value kept
    (``others``) or dropped, with the tables left empty."""
    if isinstance(tree, PooledRate):
        return leaf(tree)
    if isinstance(tree, list):
        return [_projected(value, leaf, others) for value in tree]
    if not isinstance(tree, dict):
        return tree if others else _LEFT_OUT
    kept = {key: _projected(value, leaf, others) for key, value in tree.items()}
    kept = {key: value for key, value in kept.items() if value is not _LEFT_OUT}
    return kept if kept or others else _LEFT_OUT


def _summary(tree: dict, finished: dict[str, list[int]], test_set: dict | None) -> dict:
    """summary.json: the sections' rates as they always were, then each rate's 95 % interval in the same places
    under "intervals", the training seeds each stage's rates pool, each seed's own rates where there are several,
    and what the study's test-range lock records."""
    summary = _projected(tree, lambda r: r.rate, others=True)
    summary["intervals"] = _projected(tree, lambda r: None if r.interval is None else list(r.interval), others=False)
    summary["interval_method"] = INTERVAL_METHOD
    summary["training_seeds"] = {stage: seeds for stage, seeds in finished.items() if seeds}
    seeds = sorted({seed for stage_seeds in finished.values() for seed in stage_seeds})
    if len(seeds) > 1:
        summary["per_training_seed"] = {
            str(seed): _projected(tree, lambda r, seed=seed: r.per_seed.get(seed, _LEFT_OUT), others=False)
            for seed in seeds}
    if test_set is not None:
        summary["test_set"] = test_set
    return summary


def _training_seed_table(runs: EvaluationRuns, cfg: StudyConfig) -> Table | None:
    """Each evaluation's success per training seed beside the pooled rate; None with one seed throughout."""
    seeds = sorted({seed for evaluation in runs.runs for seed in runs.training_seeds(evaluation)})
    if len(seeds) < 2:
        return None
    order = [*cfg.in_domain_connectors, *cfg.out_of_domain_connectors, cfg.finetune_connector]
    rows = []
    for evaluation in runs.runs:
        by_seed = runs.seed_records(evaluation)
        present = {r.metrics.connector for records in by_seed.values() for r in records}
        connectors = [c for c in dict.fromkeys(order) if c in present]
        for one in [*connectors, None]:
            chosen = [one] if one else connectors
            groups = runs.seed_groups(evaluation, chosen)
            rows.append([evaluation, one or "all", runs.rate_cell(evaluation, chosen),
                         *(format_rate(groups[seed]) if seed in groups else "" for seed in seeds)])
    return Table("Success per training seed, beside every seed's episodes pooled",
                 ["evaluation", "connector", "all training seeds", *(f"training seed {seed}" for seed in seeds)], rows,
                 f"Pooled intervals: {INTERVAL_METHOD}; each seed's: Wilson over its episodes.")


def write_results(root: Path, results: Path, cfg: StudyConfig, wall_s: dict, environment: dict,
                  log: Callable[[str], None] = print, state_facts: dict | None = None,
                  finished: dict[str, list[int]] | None = None, test_set: dict | None = None) -> dict:
    """The study's tables, summary and record in ``results``; ``finished``: the training seeds that finished each
    seeded stage (default: seed 0 every stage); ``test_set``: what the test-range lock records."""
    results.mkdir(parents=True, exist_ok=True)
    state_facts = state_facts or {}
    finished = finished or {stage: [0] for stage in SEEDED_STAGES}
    # Spawned, not forked: the study process has run torch, whose thread pools a fork would inherit.
    with ProcessPoolExecutor(max_workers=cfg.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        runs = EvaluationRuns(root, pool)
        ablations, replanned, dagger_rounds = _load_runs(root, cfg, runs, finished)

    per_seed = _training_seed_table(runs, cfg)
    tables = [*_paper_tables(runs, cfg),
              *_probe_tables(runs, cfg, ablations, replanned, dagger_rounds, state_facts, finished),
              *([("training_seeds", per_seed)] if per_seed else []),
              ("failures", _failure_table(runs)), ("in_hand_shift", _in_hand_shift_table(runs)),
              ("approach", _approach_table(runs)), ("tip_in", _tip_in_table(runs)),
              ("penetration", _penetration_table(runs))]
    markdown = [f"# Study results\n\nGenerated by `{environment['command']}`; settings in `run_info.json`. "
                f"Success rates pool the episodes of every training seed that finished the stage (training seeds: "
                f"{_seeds_by_stage(finished)}); intervals: {INTERVAL_METHOD}.\n"]
    if test_set is not None:
        markdown[0] += (f"\nEvaluated on test seeds ({test_set['seeds']}); the test set has been reused "
                        f"{test_set['times_reused']} time(s) (`{test_set['lock']}`).\n")
    for name, table in tables:
        markdown.append(table.to_markdown())
        _write_text(results / f"{name}.csv", table.to_csv())
    _write_text(results / "tables.md", "\n\n".join(markdown) + "\n")

    summary = _summary(_rate_tree(runs, cfg, ablations, replanned, dagger_rounds, state_facts, finished, wall_s),
                       finished, test_set)
    _write_text(results / "summary.json", json.dumps(summary, indent=2))
    _write_text(results / "run_info.json", json.dumps({"environment": environment, "study": asdict(cfg),
                                                       "seeds": _seeds(cfg, finished), "wall_time_s": wall_s,
                                                       **({"test_set": test_set} if test_set else {})}, indent=2))
    _plots(runs, results / "report", log)
    log(f"results: {results / 'tables.md'}")
    return summary


def _seeds_by_stage(finished: dict[str, list[int]]) -> str:
    return "; ".join(f"{stage} {', '.join(map(str, seeds))}" for stage, seeds in finished.items() if seeds)


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f"{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _seeds(cfg: StudyConfig, finished: dict[str, list[int]]) -> dict:
    seeds = {"demos": f"{cfg.seed}..{cfg.seed + cfg.demos_per_connector - 1} per connector",
             "evaluation": f"{cfg.eval_seed}..{cfg.eval_seed + cfg.eval_episodes - 1} per connector",
             "probes": f"{cfg.eval_seed}..{cfg.eval_seed + cfg.episodes_per_probe - 1} per connector",
             "finetune_demos": f"{FINETUNE_SEED}..{FINETUNE_SEED + cfg.finetune_demos - 1}",
             "training_seeds": {stage: seeds for stage, seeds in finished.items() if seeds}}
    if cfg.dagger_rollouts:
        seeds["dagger_rollouts"] = [f"{dagger_seed(r)}..{dagger_seed(r) + cfg.dagger_rollouts - 1} per connector"
                                    for r in range(1, cfg.dagger_rounds + 1)]
    return seeds


def _plots(runs: EvaluationRuns, out: Path, log: Callable[[str], None]) -> None:
    """cdp-report's comparison of the in-domain runs (success per connector, Fz traces, peaks), each policy's
    training seeds together."""
    inputs = [RunInput(_label(name), training_seed_root(runs.root, seed) / "eval" / name)
              for name in POLICIES for seed in runs.training_seeds(f"eval/{name}")]
    left_out = [left for run in inputs for left in find_episodes(run)[1]]
    records = [replace(r, metrics=replace(r.metrics, run=_label(name))) for name in POLICIES
               for records in runs.seed_records(f"eval/{name}").values() for r in records]
    options = ReportOptions(group_by=("connector", "run"), compare=True, paper_reference=True)
    write_report(build_content(inputs, records, left_out, options), out)
    log(f"plots: {out / 'report.html'}")
