"""Collecting a run of episodes: one MCAP per episode plus ``index.json``, resumable and parallel.

A run directory holds ``<connector>_s<seed>.mcap`` files and ``index.json`` (rewritten atomically
after every finished episode). Rerunning the same command skips finished episodes; an episode cut
short by a crash is left as ``*.mcap.partial`` and is recorded again. A rerun that asks for another
controller or other simulator settings than the finished episodes were recorded with is refused, so a
run never mixes the two.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

from cdp_data.errors import EpisodeFileError
from cdp_data.mcap_writer import EPISODE_METADATA, PARTIAL_SUFFIX
from cdp_sim.config import SimConfig
from cdp_sim.tomlconfig import dataclass_from_dict, dataclass_to_dict, table_digest

INDEX_NAME = "index.json"


@dataclass(frozen=True)
class Job:
    connector: str
    seed: int
    controller: str

    @property
    def filename(self) -> str:
        name = Path(self.connector).stem  # a connector given as a TOML path is named by its file
        return f"{name}_s{self.seed:06d}.mcap"


def plan_jobs(connectors: list[str], episodes: int, seed: int, controller: str) -> list[Job]:
    """Episode i of every connector uses seed ``seed + i``."""
    return [Job(c, seed + i, controller) for c in connectors for i in range(episodes)]


def sim_config_hash(cfg: SimConfig) -> str:
    return table_digest(dataclass_to_dict(cfg))


def _row_from_file(path: Path) -> dict | None:
    from mcap.reader import make_reader

    try:
        with path.open("rb") as f:
            for record in make_reader(f).iter_metadata():
                if record.name == EPISODE_METADATA:
                    m = record.metadata
                    return {"file": path.name, "connector": m["connector"], "seed": int(m["seed"]),
                            "controller": m["controller"], "success": m["outcome"] == "success",
                            "termination_reason": m["termination_reason"], "duration_s": float(m["duration_s"])}
    except Exception:  # an unreadable leftover is simply recorded again
        return None
    return None


def _recorded_sim_config(path: Path) -> SimConfig | None:
    """The simulator settings an episode file was recorded with (fields added since at their defaults)."""
    from mcap.reader import make_reader

    try:
        with path.open("rb") as f:
            m = next(r.metadata for r in make_reader(f).iter_metadata() if r.name == EPISODE_METADATA)
        return dataclass_from_dict(SimConfig, json.loads(m["sim_config"]), str(path))
    except Exception:  # unreadable, or settings this version no longer knows
        return None


class RunIndex:
    """The run's table of finished episodes, kept in ``index.json``."""

    def __init__(self, out: Path):
        self.path = out / INDEX_NAME
        self.rows: dict[str, dict] = {}
        if self.path.is_file():
            try:
                self.rows = {r["file"]: r for r in json.loads(self.path.read_text())["episodes"]}
            except (json.JSONDecodeError, KeyError, TypeError):
                self.rows = {}
        for mcap in out.glob("*.mcap"):  # finished files the index missed (killed right after the rename)
            if mcap.name not in self.rows and (row := _row_from_file(mcap)):
                self.rows[mcap.name] = row
        self.rows = {name: r for name, r in self.rows.items() if (out / name).is_file()}

    def add(self, row: dict) -> None:
        self.rows[row["file"]] = row
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(json.dumps({"episodes": sorted(self.rows.values(), key=lambda r: r["file"])}, indent=1))
        os.replace(tmp, self.path)


_ENVS: dict = {}


def record_episode(job: Job, out: Path, cfg: SimConfig) -> dict:
    """Run and record one episode (in this process); returns its index row."""
    from cdp_data.controllers import controller_factory
    from cdp_data.recorder import EpisodeRecorder
    from cdp_sim.env import InsertionEnv
    from cdp_sim.rollout import run_episode

    make_controller = controller_factory(job.controller)  # before the env: see controller_factory
    key = (job.connector, id(cfg))
    if key not in _ENVS:
        _ENVS[key] = InsertionEnv(job.connector, cfg)
    env = _ENVS[key]
    controller = make_controller(env)
    description = controller.describe()
    recorder = EpisodeRecorder(out / job.filename, controller=job.controller,
                               controller_config_hash=description["config_hash"],
                               thresholds=description.get("thresholds"),
                               controller_config=description.get("config"))
    try:
        result = run_episode(env, controller, job.seed, observers=[recorder])
    except BaseException:
        recorder.writer.abort()
        raise
    recorder.finish(result, cfg)
    return {"file": job.filename, "connector": result.connector, "seed": result.seed, "controller": job.controller,
            "success": result.success, "termination_reason": result.termination_reason,
            "duration_s": round(result.duration_s, 4), "peak_fz_n": round(result.peak_fz_n, 4),
            "wall_s": round(result.wall_s, 4), "sim_config_hash": sim_config_hash(cfg)}


def pending_jobs(jobs: list[Job], out: Path, index: RunIndex, cfg: SimConfig) -> tuple[list[Job], list[Path]]:
    """Jobs still to run, and leftover partial files from an interrupted run (to be redone)."""
    settings = sim_config_hash(cfg)
    for job in jobs:
        if not (row := index.rows.get(job.filename)):
            continue
        if row["controller"] != job.controller:
            raise EpisodeFileError(out / job.filename, f"recorded with controller '{row['controller']}', not "
                                   f"'{job.controller}'; record this run into another --out")
        # The index's digest is the fast check; where it is missing or from an older config layout, the
        # file's own settings decide.
        if row.get("sim_config_hash") != settings:
            if _recorded_sim_config(out / job.filename) != cfg:
                raise EpisodeFileError(out / job.filename, "recorded with other simulator settings (--config) "
                                       "than this run's; record this run into another --out")
            row["sim_config_hash"] = settings
    todo = [j for j in jobs if j.filename not in index.rows]
    stale = [out / (j.filename + PARTIAL_SUFFIX) for j in todo if (out / (j.filename + PARTIAL_SUFFIX)).exists()]
    return todo, stale


@contextmanager
def _one_torch_thread() -> Iterator[None]:
    """Processes started inside run torch on one thread (they read these variables when they start): episode
    workers share the cores, and a policy rollout in each on every core's threads ran ~8 times slower."""
    saved = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    os.environ.update({k: "1" for k in saved})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_jobs(jobs: list[Job], out: Path, cfg: SimConfig, workers: int,
             on_done: Callable[[dict], None]) -> Iterator[dict]:
    """Record ``jobs``, in ``workers`` processes when more than one; yields rows as episodes finish."""
    if workers <= 1:
        for job in jobs:
            row = record_episode(job, out, cfg)
            on_done(row)
            yield row
        return
    # Spawned, not forked: each worker makes its own EGL context.
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        with _one_torch_thread():  # the workers start during the submits
            futures = [pool.submit(record_episode, job, out, cfg) for job in jobs]
        for future in as_completed(futures):
            row = future.result()
            on_done(row)
            yield row
