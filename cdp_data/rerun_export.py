"""An episode as a Rerun recording (``.rrd``): every rerun-sdk call of the project lives here.

Rerun's Python API changes between releases, so the version is pinned (``rerun-sdk==0.41.0``) and
nothing else imports ``rerun``. The ``.rrd`` is derived from the MCAP file, which stays the record.

One recording per episode, on a single timeline ``sensor_time`` (the streams' ``header.stamp``;
Rerun's own ``log_time`` is switched off so the file depends only on the episode):

========================  =====================================================
entity                    what
========================  =====================================================
``camera/wrist``          wrist image, the recorded JPEG/PNG bytes as they are
``tactile/{left,right}``  tactile images
``tactile/{side}_diff``   |o(t) − o(0)| × 4 of each tactile image
``wrench/force/{x,y,z}``  force time series, N (scalars, at the wrench's own rate)
``wrench/torque/{x,y,z}`` torque time series, N·m
``world/tcp``             measured TCP position (points), and ``world/tcp_path`` (static line strip)
``world/target``          virtual target of the hybrid controller, and ``world/target_path``
``action/{dx,dy,dz}``     commanded increments, m (scalars)
``phase``                 the phase as state changes (a lane on the timeline), when labelled
``events``                text log: phase changes and the outcome
``outcome``               static text: outcome, termination reason, the episode's metrics
========================  =====================================================
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cdp_data.mcap_reader import Episode, ImageSeries
from cdp_data.metrics import EpisodeMetrics
from cdp_data.robot import DEFAULT_SETTINGS, RobotSettings
from cdp_data.segment import UnsegmentableEpisode
from cdp_sim.config import POLICY_RATE_HZ

TIMELINE = "sensor_time"
APPLICATION_ID = "contactdp"
DIFF_GAIN = 4  # tactile differences are a few grey levels; the same gain as cdp_sim's strip
IMAGE_ENTITIES = {"wrist_image": "camera/wrist", "tactile_left_image": "tactile/left",
                  "tactile_right_image": "tactile/right"}
AXES = ("x", "y", "z")
_MEDIA_TYPES = {"jpeg": "image/jpeg", "png": "image/png"}
_AXIS_COLORS = ([230, 60, 60], [60, 170, 60], [60, 90, 230])


def blueprint() -> rrb.Blueprint:
    """Camera and tactile pads on the left, force and actions in the middle, the 3-D view on the right."""
    tactile = rrb.Grid(*(rrb.Spatial2DView(origin=f"tactile/{name}", name=f"tactile {name.replace('_', ' ')}")
                         for name in ("left", "right", "left_diff", "right_diff")), grid_columns=2)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="camera/wrist", name="wrist camera"), tactile),
            rrb.Vertical(rrb.TimeSeriesView(origin="wrench/force", name="force [N]"),
                         rrb.TimeSeriesView(origin="action", name="action [m]"),
                         rrb.StateTimelineView(origin="phase", name="phase"),
                         rrb.TextLogView(origin="events", name="events"),
                         row_shares=[3, 2, 1, 1]),
            rrb.Vertical(rrb.Spatial3DView(origin="world", name="TCP and target"),
                         rrb.TextDocumentView(origin="outcome", name="outcome"), row_shares=[4, 1]),
            column_shares=[2, 3, 3]),
        collapse_panels=True)


def _times(stamps_ns: np.ndarray) -> rr.TimeColumn:
    return rr.TimeColumn(TIMELINE, timestamp=np.asarray(stamps_ns, dtype=np.int64).astype("datetime64[ns]"))


def _set_time(rec: rr.RecordingStream, stamp_ns: int) -> None:
    rec.set_time(TIMELINE, timestamp=np.datetime64(int(stamp_ns), "ns"))


def export_episode(episode: Episode, path: str | Path, metrics: EpisodeMetrics | None = None,
                   settings: RobotSettings = DEFAULT_SETTINGS, sidecar: dict | None = None) -> Path:
    """Write ``episode`` to ``path`` as one Rerun recording with the layout of ``blueprint()``; its phases are
    segmented with the robot's ``settings`` (and the episode's ``sidecar`` facts), as the report's and
    cdp-segment's are."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recording_id = hashlib.sha256(str(episode.path.resolve()).encode()).hexdigest()[:32]
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id, send_properties=False)
    rec.set_log_time_enabled(False)
    rec.save(path, default_blueprint=blueprint())
    rec.send_recording_name(episode.path.stem)
    rec.send_recording_start_time_nanos(episode.start_ns)  # the episode's, not the export's wall clock
    with rec:
        _log_images(rec, episode)
        _log_series(rec, episode)
        _log_phase(rec, episode, settings, sidecar)
        _log_outcome(rec, episode, metrics)
    return path


def _log_images(rec: rr.RecordingStream, episode: Episode) -> None:
    for key, entity in IMAGE_ENTITIES.items():
        images = episode.images.get(key)
        if images is None:
            continue
        if all(enc in _MEDIA_TYPES for enc in images.encodings):
            rec.send_columns(entity, indexes=[_times(images.stamps_ns)], columns=rr.EncodedImage.columns(
                blob=images.payloads, media_type=[_MEDIA_TYPES[e] for e in images.encodings]))
        else:
            for i, stamp in enumerate(images.stamps_ns):
                _set_time(rec, stamp)
                rec.log(entity, rr.Image(images.frame(i)))
        if key.startswith("tactile_"):
            _log_difference(rec, f"{entity}_diff", images)


def _log_difference(rec: rr.RecordingStream, entity: str, images: ImageSeries) -> None:
    first = images.frame(0).astype(np.int16)
    for i, stamp in enumerate(images.stamps_ns):
        diff = np.clip(np.abs(images.frame(i).astype(np.int16) - first) * DIFF_GAIN, 0, 255).astype(np.uint8)
        _set_time(rec, stamp)
        rec.log(entity, rr.Image(diff))


def _log_series(rec: rr.RecordingStream, episode: Episode) -> None:
    wrench = episode.series.get("wrench")
    if wrench is not None:
        for offset, (part, unit) in enumerate((("force", "N"), ("torque", "N m"))):
            for j, axis in enumerate(AXES):
                entity = f"wrench/{part}/{axis}"
                rec.log(entity, rr.SeriesLines(names=f"{part[0].upper()}{axis} [{unit}]", colors=_AXIS_COLORS[j]),
                        static=True)
                rec.send_columns(entity, indexes=[_times(wrench.stamps_ns)],
                                 columns=rr.Scalars.columns(scalars=wrench.values[:, 3 * offset + j]))
    action = episode.series.get("action")
    if action is not None:
        for j, axis in enumerate(AXES):
            entity = f"action/d{axis}"
            rec.log(entity, rr.SeriesLines(names=f"d{axis} [m]", colors=_AXIS_COLORS[j]), static=True)
            rec.send_columns(entity, indexes=[_times(action.stamps_ns)],
                             columns=rr.Scalars.columns(scalars=action.values[:, j]))
    for key, name, color in (("tcp_pose", "tcp", [240, 160, 30]), ("target_pose", "target", [40, 140, 240])):
        pose = episode.series.get(key)
        if pose is None:
            continue
        rec.log(f"world/{name}_path", rr.LineStrips3D([pose.values], colors=color, radii=0.00005), static=True)
        rec.send_columns(f"world/{name}", indexes=[_times(pose.stamps_ns)],
                         columns=rr.Points3D.columns(positions=pose.values))
        rec.log(f"world/{name}", rr.Points3D.from_fields(radii=0.0004, colors=color, labels=name), static=True)


def _log_phase(rec: rr.RecordingStream, episode: Episode, settings: RobotSettings, sidecar: dict | None) -> None:
    """Phases as segmented from force and position (as cdp-segment labels them), so rollouts and
    real bags get them too; an episode that never touched the socket has none."""
    try:
        phases = settings.segment(episode, POLICY_RATE_HZ, sidecar).labels
    except (UnsegmentableEpisode, KeyError):
        return
    for stamp, phase in phases.changes():
        _set_time(rec, stamp)
        rec.log("phase", rr.StateChange(state=phase))
        rec.log("events", rr.TextLog(f"phase: {phase}", level="INFO"))


def _log_outcome(rec: rr.RecordingStream, episode: Episode, metrics: EpisodeMetrics | None) -> None:
    meta = episode.metadata
    outcome = metrics.outcome if metrics else str(meta.get("outcome", "unknown"))
    reason = metrics.termination_reason if metrics else str(meta.get("termination_reason", "unknown"))
    lines = [f"# {episode.path.name}", "", f"**outcome**: {outcome} ({reason})", ""]
    for key in ("connector", "seed", "controller"):
        if key in meta:
            lines.append(f"- {key}: {meta[key]}")
    if metrics:
        lines += [f"- completion time: {metrics.completion_time_s:.3f} s", f"- mean Fz: {metrics.mean_fz_n:.3f} N",
                  f"- peak Fz: {metrics.peak_fz_n:.3f} N", f"- outcome from: {metrics.outcome_source}"]
    if episode.recovery:
        lines.append(f"- {'warning' if episode.cut_short else 'note'}: {episode.recovery}")
    rec.log("outcome", rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True)
    _set_time(rec, episode.end_ns)
    rec.log("events", rr.TextLog(f"outcome: {outcome} ({reason})", level="INFO" if outcome == "success" else "WARN"))


def viewer_available() -> str | None:
    """Why the viewer cannot be opened here, or None when it can (a ``rerun`` binary and a display)."""
    if shutil.which("rerun") is None and not (Path(sys.executable).parent / "rerun").exists():
        return "the rerun viewer binary is not installed"
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (DISPLAY/WAYLAND_DISPLAY unset)"
    return None


def view(path: str | Path) -> str | None:
    """Open ``path`` in the Rerun viewer, detached; returns why it could not, or None when it opened."""
    problem = viewer_available()
    if problem:
        return problem
    local = Path(sys.executable).parent / "rerun"
    binary = str(local) if local.exists() else shutil.which("rerun")
    subprocess.Popen([binary, str(path)], start_new_session=True, stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL)
    return None
