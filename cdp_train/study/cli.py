"""``cdp-study``: the paper's experiments in simulation, end to end, in one resumable command."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from cdp_train.study.config import STUDIES_DIR, load_study, shipped_study_names, study_description, study_file
from cdp_train.study.lock import LOCK_SUFFIX, TestRangeLock
from cdp_train.study.protocol import STAGES
from cdp_train.study.stages import Study


def _fail(message: str) -> None:
    click.echo(f"cdp-study: error: {message}", err=True)
    sys.exit(2)


def _shipped_studies() -> str:
    lines = [f"  {name:16} {study_description(name)}" for name in shipped_study_names()]
    return "\b\nShipped studies (" + str(STUDIES_DIR) + "):\n" + "\n".join(lines)


@click.command(epilog=_shipped_studies())
@click.argument("study")
@click.option("--set", "settings", multiple=True, metavar="FIELD=VALUE",
              help="Override a field of the study (repeatable): a TOML value or a bare word, 'none' unsets an "
                   "optional field, FIELD may reach into a table, e.g. --set epochs=20 --set checkpoint=best "
                   "--set policy_overrides.lr=1e-4. A resumed study keeps its finished DAgger rounds when "
                   "dagger_rounds grows.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Working directory for episodes, datasets and policies (default: the study's out).")
@click.option("--results", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where the tables, plots and summary.json go (default: the study's results).")
@click.option("--workers", default=None, type=click.IntRange(min=1), help="Parallel episode workers.")
@click.option("--backend", type=click.Choice(["local", "ray"]), default=None,
              help="Record the episodes in local worker processes or as Ray tasks (default: the study's backend).")
@click.option("--ray-address", "address", default=None, metavar="ADDR",
              help="With --backend ray: the cluster's address (default: a Ray started on this machine).")
@click.option("--stages", default=None, help=f"Comma-separated stages to run (default: the study's stages; all of "
                                            f"them, {','.join(STAGES)}, unless its file names fewer).")
@click.option("--rerun-test", is_flag=True,
              help=f"Evaluate on test seeds although the study evaluated on them with other settings; the study's "
                   f"lock (<study>{LOCK_SUFFIX} beside its file) and its results record the reuse of the test set.")
def main(study: str, settings: tuple[str, ...], out: Path | None, results: Path | None, workers: int | None,
         backend: str | None, address: str | None, stages: str, rerun_test: bool) -> None:
    """Run (or resume) STUDY, a shipped study's name or a study .toml file; a rerun skips the stages that
    are done."""
    chosen = None if stages is None else tuple(s.strip() for s in stages.split(",") if s.strip())
    unknown = [s for s in chosen or () if s not in STAGES]
    if unknown or chosen == ():
        _fail(f"unknown stage '{unknown[0]}' (stages: {', '.join(STAGES)})" if unknown
              else f"--stages selects no stage (stages: {', '.join(STAGES)})")
    where = ([f"out={json.dumps(str(out))}"] if out else []) + (
        [f"results={json.dumps(str(results))}"] if results else []) + ([f"workers={workers}"] if workers else []) + (
        [f"backend={backend}"] if backend else []) + ([f"ray_address={json.dumps(address)}"] if address else [])
    from cdp_train.checkpoint import CheckpointError  # torch: not for --help

    try:
        cfg = load_study(study, [*where, *settings])
        from cdp_data.ray_backend import check_backend

        check_backend(cfg.backend, cfg.ray_address)
        lock = TestRangeLock(study_file(study), rerun_test)
        Study(cfg, log=lambda line: click.echo(line, err=True), test_lock=lock).run(chosen or cfg.study_stages)
    except (ValueError, CheckpointError) as err:
        _fail(str(err))


if __name__ == "__main__":
    main()
