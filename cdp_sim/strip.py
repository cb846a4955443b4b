"""A contact sheet of one scripted-demonstrator episode: wrist and tactile frames side by side.

Columns are evenly spaced policy steps, first (the reset observation) and last (the observation the
episode ended on) included; rows are the wrist RGB, both tactile images and the left pad's change
since the start of the episode, which shows where contact presses the gel.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import cv2
import numpy as np

from cdp_sim.config import SimConfig
from cdp_sim.demonstrator import ScriptedDemonstrator
from cdp_sim.env import InsertionEnv

TILE_PX = 128
SEPARATOR_PX = 2
LABEL_PX = 34  # header band above each column: time and phase
ROW_LABEL_PX = 64  # band left of each row: what the row shows
DIFF_GAIN = 4.0
ROW_NAMES = ("wrist", "tactile L", "tactile R", "|L-L0|x4")
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TEXT = (230, 230, 230)
_DARK = (30, 30, 30)


def save_episode_strip(connector: str, seed: int, path: str | Path, frames: int = 6,
                       config: SimConfig | None = None) -> Path:
    """Run one scripted episode of ``connector`` from ``seed`` and save its strip as a PNG at ``path``.

    Each column is labelled with its time and the demonstrator phase chosen from that observation
    (the last column, which no action follows, with the episode's termination reason).
    """
    if frames < 2:
        raise ValueError("frames must be at least 2 (the first and the last step)")
    env = InsertionEnv(connector, config or SimConfig())
    try:
        observations, times, labels = _rollout(env, seed)
    finally:
        env.close()
    steps = np.unique(np.linspace(0, len(observations) - 1, frames).round().astype(int))
    first_left = observations[0]["tactile_left"].astype(np.int16)
    columns = []
    for k in steps:
        obs = observations[k]
        diff = np.abs(obs["tactile_left"].astype(np.int16) - first_left) * DIFF_GAIN
        images = (obs["wrist_rgb"], obs["tactile_left"], obs["tactile_right"],
                  np.clip(diff, 0, 255).astype(np.uint8))
        columns.append(_column([_tile(image) for image in images], f"{times[k]:.2f} s", labels[k]))
    grid = _hstack([_row_labels(), *columns])
    return _write_png(grid, Path(path))


def _rollout(env: InsertionEnv, seed: int) -> tuple[list[dict], list[float], list[str]]:
    """Every observation of one episode, final one included, with its time and label."""
    demonstrator = ScriptedDemonstrator(env.cfg.controller)
    obs, info = env.reset(seed=seed)
    demonstrator.reset(obs, info)
    observations, times, labels = [obs], [info["time_s"]], []
    while True:
        decision = demonstrator.act(obs, info)
        labels.append(decision.phase)
        obs, _, terminated, truncated, info = env.step(np.asarray(decision.action, dtype=np.float32))
        observations.append(obs)
        times.append(info["time_s"])
        if terminated or truncated:
            labels.append(str(info["termination_reason"]))
            return observations, times, labels


def _tile(rgb: np.ndarray) -> np.ndarray:
    """An RGB image as a BGR tile of TILE_PX square."""
    tile = cv2.resize(rgb, (TILE_PX, TILE_PX), interpolation=cv2.INTER_NEAREST)
    return cv2.cvtColor(tile, cv2.COLOR_RGB2BGR)


def _column(tiles: list[np.ndarray], time_label: str, phase_label: str) -> np.ndarray:
    header = np.full((LABEL_PX, TILE_PX, 3), _DARK, np.uint8)
    cv2.putText(header, time_label, (4, 14), _FONT, 0.4, _TEXT, 1, cv2.LINE_AA)
    cv2.putText(header, phase_label, (4, 29), _FONT, 0.4, _TEXT, 1, cv2.LINE_AA)
    return _vstack([header, *tiles])


def _row_labels() -> np.ndarray:
    bands = [np.full((LABEL_PX, ROW_LABEL_PX, 3), _DARK, np.uint8)]
    for name in ROW_NAMES:
        band = np.full((TILE_PX, ROW_LABEL_PX, 3), _DARK, np.uint8)
        cv2.putText(band, name, (3, TILE_PX // 2), _FONT, 0.33, _TEXT, 1, cv2.LINE_AA)
        bands.append(band)
    return _vstack(bands)


def _vstack(parts: list[np.ndarray]) -> np.ndarray:
    gap = np.full((SEPARATOR_PX, parts[0].shape[1], 3), _DARK, np.uint8)
    return np.vstack([x for part in parts for x in (gap, part)][1:])


def _hstack(parts: list[np.ndarray]) -> np.ndarray:
    gap = np.full((parts[0].shape[0], SEPARATOR_PX, 3), _DARK, np.uint8)
    return np.hstack([x for part in parts for x in (gap, part)][1:])


def _write_png(image: np.ndarray, path: Path) -> Path:
    """Write atomically: a temporary PNG in the target's directory, then a rename over the target."""
    path.parent.mkdir(parents=True, exist_ok=True)
    # A unique name rather than mkstemp, whose 0600 mode would survive the rename.
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex}.png")
    try:
        if not cv2.imwrite(str(tmp), image):
            raise OSError(f"could not write {path}")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
