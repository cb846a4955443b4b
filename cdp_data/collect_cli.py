"""``cdp-collect``: run scripted demonstrations in the simulator and report their outcomes."""

from __future__ import annotations

import json
import sys
import time
from collections import Counter
from pathlib import Path

import click

from cdp_sim.config import SimConfig, load_sim_config
from cdp_sim.connectors import shipped_connector_names
from cdp_sim.errors import ConfigError


def _fail(message: str) -> None:
    click.echo(f"cdp-collect: error: {message}", err=True)
    sys.exit(2)


@click.command()
@click.option("--connector", "connectors", default="te_mini_umnl_6", show_default=True,
              help="Connector name(s), comma-separated, paths to connector TOML files, or 'all'.")
@click.option("--episodes", default=5, show_default=True, type=click.IntRange(min=1), help="Episodes per connector.")
@click.option("--seed", default=0, show_default=True, type=int, help="Episode i uses seed SEED + i.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Directory for the run's outcome table (episodes.jsonl).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Simulator settings (TOML with [physics], [controller], ... tables).")
@click.option("--strip", "strip_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also save a PNG strip of wrist and tactile frames of the first episode.")
@click.option("--list-connectors", is_flag=True, help="Print the shipped connector names, one per line, and exit.")
def main(connectors: str, episodes: int, seed: int, out: Path | None, config_path: Path | None,
         strip_path: Path | None, list_connectors: bool) -> None:
    """Collect scripted demonstrations (approach -> alignment -> insertion) and print their outcomes."""
    if list_connectors:
        for name in shipped_connector_names():
            click.echo(name)
        return
    try:
        cfg = load_sim_config(config_path) if config_path else SimConfig()
        names = shipped_connector_names() if connectors == "all" else [
            c.strip() for c in connectors.split(",") if c.strip()]
        _collect(names, episodes, seed, out, cfg, strip_path)
    except ConfigError as err:
        _fail(str(err))


def _collect(names: list[str], episodes: int, seed: int, out: Path | None, cfg: SimConfig,
             strip_path: Path | None) -> None:
    # Imported here so `--list-connectors` and `--help` stay instant.
    from cdp_sim.demonstrator import ScriptedDemonstrator
    from cdp_sim.env import InsertionEnv
    from cdp_sim.rollout import run_episode

    envs = {name: InsertionEnv(name, cfg) for name in names}  # validates every connector before running
    jobs = [(name, seed + i) for name in names for i in range(episodes)]
    results = []
    start = time.perf_counter()
    table = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        table = (out / "episodes.jsonl").open("a")
    try:
        with click.progressbar(jobs, label="episodes", show_eta=True, show_pos=True,
                               item_show_func=lambda j: j and f"{j[0]} seed {j[1]}") as bar:
            for name, episode_seed in bar:
                env = envs[name]
                result = run_episode(env, ScriptedDemonstrator(env.cfg.controller), episode_seed)
                results.append(result)
                if table is not None:
                    table.write(json.dumps(_row(result)) + "\n")
                    table.flush()
    finally:
        if table is not None:
            table.close()
    wall = time.perf_counter() - start
    for r in results:
        click.echo(f"{r.connector:24s} seed {r.seed:5d}  {'success' if r.success else 'FAILURE':8s} "
                   f"{r.termination_reason:12s} {r.duration_s:5.2f} s  peak Fz {r.peak_fz_n:5.2f} N")
    successes = sum(r.success for r in results)
    reasons = Counter(r.termination_reason for r in results if not r.success)
    failures = ", ".join(f"{k}: {v}" for k, v in sorted(reasons.items())) or "none"
    click.echo(f"{successes}/{len(results)} succeeded; failures by reason: {failures}; wall time {wall:.1f} s")
    if strip_path is not None:
        from cdp_sim.strip import save_episode_strip

        click.echo(f"strip: {save_episode_strip(names[0], seed, strip_path, config=cfg)}")


def _row(result) -> dict:
    return {"connector": result.connector, "seed": result.seed, "success": result.success,
            "termination_reason": result.termination_reason, "duration_s": round(result.duration_s, 4),
            "peak_fz_n": round(result.peak_fz_n, 4), "wall_s": round(result.wall_s, 4)}


if __name__ == "__main__":
    main()
