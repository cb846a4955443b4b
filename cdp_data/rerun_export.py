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
``world/<frame>/…``       the file's frame tree (``/tf_static``, ``/tf``; ``cdp_data.topics.FRAMES``) as
                          transforms with axes, ``world/gripper`` from ``tcp_pose`` where no ``/tf`` gives it;
                          the socket's cavity and the plug as boxes (from the connector spec in the metadata)
``camera``                the wrist camera's pose in the world at each image, and at ``camera/wrist`` its
                          pinhole (``/wrist_camera/camera_info``), so the 3-D view shows the image in place
``action/{dx,dy,dz}``     commanded increments, m (scalars)
``phase``                 the phase as state changes (a lane on the timeline); an episode that never touched
                          the socket is in approach throughout, then its outcome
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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from cdp_data.bags import is_bag, read_bag
from cdp_data.drivers import episode_driver
from cdp_data.mcap_reader import Episode, ImageSeries
from cdp_data.metrics import EpisodeMetrics
from cdp_data.robot import DEFAULT_SETTINGS, RobotSettings
from cdp_data.segment import UnsegmentableEpisode
from cdp_data.topics import VIEWER_STREAMS
from cdp_sim.config import POLICY_RATE_HZ

TIMELINE = "sensor_time"
APPLICATION_ID = "contactdp"
DIFF_GAIN = 4  # tactile differences are a few grey levels; the same gain as cdp_sim's strip
IMAGE_ENTITIES = {"wrist_image": "camera/wrist", "tactile_left_image": "tactile/left",
                  "tactile_right_image": "tactile/right"}
AXES = ("x", "y", "z")
_MEDIA_TYPES = {"jpeg": "image/jpeg", "png": "image/png"}
_AXIS_COLORS = ([230, 60, 60], [60, 170, 60], [60, 90, 230])
FRAME_AXIS_M = 0.005  # axes drawn at each frame, a few millimetres long like the parts
IMAGE_PLANE_M = 0.02  # where the 3-D view draws the wrist image in front of the camera


def blueprint() -> rrb.Blueprint:
    """Camera and tactile pads on the left, the 3-D replay in the middle, force, actions and phases on the right."""
    tactile = rrb.Grid(*(rrb.Spatial2DView(origin=f"tactile/{name}", name=f"tactile {name.replace('_', ' ')}")
                         for name in ("left", "right", "left_diff", "right_diff")), grid_columns=2)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="camera/wrist", name="wrist camera"), tactile),
            rrb.Vertical(rrb.Spatial3DView(origin="/", contents=["+ /world/**", "+ /camera/**"], name="3-D replay"),
                         rrb.TextDocumentView(origin="outcome", name="outcome"), row_shares=[5, 1]),
            rrb.Vertical(rrb.TimeSeriesView(origin="wrench/force", name="force [N]"),
                         rrb.TimeSeriesView(origin="action", name="action [m]"),
                         rrb.StateTimelineView(origin="phase", name="phase"),
                         rrb.TextLogView(origin="events", name="events"),
                         row_shares=[3, 2, 1, 1]),
            column_shares=[2, 4, 3]),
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
    outcome = metrics.outcome if metrics else str(episode.metadata.get("outcome", "unknown"))
    with rec:
        _log_images(rec, episode)
        _log_series(rec, episode)
        _log_scene(rec, episode, read_frames(episode.path))
        _log_phase(rec, episode, settings, sidecar, outcome)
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


def _log_phase(rec: rr.RecordingStream, episode: Episode, settings: RobotSettings, sidecar: dict | None,
               outcome: str) -> None:
    """Phases as segmented from force and position (as cdp-segment labels them), so rollouts and
    real bags get them too; an episode that never touched the socket stays in approach, then ends in its outcome."""
    try:
        changes = settings.segment(episode, POLICY_RATE_HZ, sidecar).labels.changes()
    except (UnsegmentableEpisode, KeyError):
        changes = [(episode.start_ns, "approach")]
        if outcome in ("success", "failure"):
            changes.append((episode.end_ns, outcome))
    for stamp, phase in changes:
        _set_time(rec, stamp)
        rec.log("phase", rr.StateChange(state=phase))
        rec.log("events", rr.TextLog(f"phase: {phase}", level="INFO"))


def _log_outcome(rec: rr.RecordingStream, episode: Episode, metrics: EpisodeMetrics | None) -> None:
    meta = episode.metadata
    outcome = metrics.outcome if metrics else str(meta.get("outcome", "unknown"))
    reason = metrics.termination_reason if metrics else str(meta.get("termination_reason", "unknown"))
    lines = [f"# {episode.path.name}", "", f"**outcome**: {outcome} ({reason})", ""]
    facts = {"connector": meta.get("connector"), "seed": meta.get("seed"), "driver": episode_driver(meta)}
    lines += [f"- {key}: {value}" for key, value in facts.items() if value is not None]
    if metrics:
        lines += [f"- completion time: {metrics.completion_time_s:.3f} s", f"- mean Fz: {metrics.mean_fz_n:.3f} N",
                  f"- peak Fz: {metrics.peak_fz_n:.3f} N", f"- outcome from: {metrics.outcome_source}"]
    if episode.recovery:
        lines.append(f"- {'warning' if episode.cut_short else 'note'}: {episode.recovery}")
    rec.log("outcome", rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True)
    _set_time(rec, episode.end_ns)
    rec.log("events", rr.TextLog(f"outcome: {outcome} ({reason})", level="INFO" if outcome == "success" else "WARN"))


@dataclass
class FrameTrack:
    """One frame of a file's frame tree: its parent, and its pose there at each stamp (one stamp when fixed)."""

    parent: str
    fixed: bool
    stamps_ns: np.ndarray
    translations: np.ndarray  # (n, 3), m
    quats_xyzw: np.ndarray  # (n, 4)

    def at(self, stamp_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """The latest pose at ``stamp_ns`` (the first before the first stamp)."""
        i = max(int(np.searchsorted(self.stamps_ns, stamp_ns, side="right")) - 1, 0)
        return self.translations[i], self.quats_xyzw[i]


@dataclass
class SceneFrames:
    frames: dict[str, FrameTrack] = field(default_factory=dict)
    camera_info: object | None = None  # the wrist camera's first sensor_msgs/msg/CameraInfo

    def entity(self, frame: str) -> str:
        """The entity of a frame: its chain of parents under ``world`` (a root named world is that entity)."""
        chain = [frame]
        while chain[-1] in self.frames and len(chain) <= len(self.frames):
            chain.append(self.frames[chain[-1]].parent)
        chain = chain[::-1][1:] if chain[-1] == "world" else chain[::-1]
        return "/".join(["world", *chain])

    def world_pose(self, frame: str, stamp_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """The pose (translation, rotation matrix) of ``frame`` in its tree's root at ``stamp_ns``."""
        translation, rotation = np.zeros(3), np.eye(3)
        while frame in self.frames:
            t, q = self.frames[frame].at(stamp_ns)
            local = _rotation(q)  # of the frame in its parent
            translation, rotation = local @ translation + t, local @ rotation
            frame = self.frames[frame].parent
        return translation, rotation


def _rotation(q_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = q_xyzw / np.linalg.norm(q_xyzw)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _quat_xyzw(rotation: np.ndarray) -> np.ndarray:
    w = np.sqrt(max(1.0 + np.trace(rotation), 1e-12)) / 2
    return np.array([(rotation[2, 1] - rotation[1, 2]) / (4 * w), (rotation[0, 2] - rotation[2, 0]) / (4 * w),
                     (rotation[1, 0] - rotation[0, 1]) / (4 * w), w])


def _viewer_messages(path: Path, topics: set[str]):
    """(topic, decoded message) of ``topics`` in an episode file or bag folder, in file order: the streams the
    episode reader leaves aside. A file that cannot give them (cut short, damaged) gives what it can."""
    decoders = DecoderFactory()
    try:
        if is_bag(path):
            bag = read_bag(path)
            records = ((bag.schemas[bag.channels[m.channel_id].schema_id], bag.channels[m.channel_id], m)
                       for m in bag.messages if bag.channels[m.channel_id].topic in topics)
            for schema, channel, message in records:
                yield channel.topic, decoders.decoder_for("cdr", schema)(message.data)
            return
        with path.open("rb") as stream:
            for schema, channel, message in make_reader(stream).iter_messages(topics=sorted(topics)):
                yield channel.topic, decoders.decoder_for("cdr", schema)(message.data)
    except Exception:  # the reader has judged the file already: the replay keeps what could be read
        return


def read_frames(path: Path) -> SceneFrames:
    """The frame tree (``/tf_static``, ``/tf``) and the wrist camera's intrinsics recorded in an episode."""
    streams = VIEWER_STREAMS
    topics = {streams["tf_static"].topic, streams["tf"].topic, streams["wrist_camera_info"].topic}
    poses: dict[str, list] = {}
    scene = SceneFrames()
    for topic, message in _viewer_messages(path, topics):
        if topic == streams["wrist_camera_info"].topic:
            scene.camera_info = scene.camera_info or message
            continue
        for tf in message.transforms:
            stamp = int(tf.header.stamp.sec) * 10**9 + int(tf.header.stamp.nanosec)
            t, r = tf.transform.translation, tf.transform.rotation
            poses.setdefault(tf.child_frame_id, []).append(
                (tf.header.frame_id, topic == streams["tf_static"].topic, stamp, (t.x, t.y, t.z), (r.x, r.y, r.z, r.w)))
    for child, rows in poses.items():
        rows.sort(key=lambda row: row[2])
        scene.frames[child] = FrameTrack(rows[-1][0], all(row[1] for row in rows),
                                         np.array([row[2] for row in rows], dtype=np.int64),
                                         np.array([row[3] for row in rows]), np.array([row[4] for row in rows]))
    return scene


def _log_scene(rec: rr.RecordingStream, episode: Episode, scene: SceneFrames) -> None:
    """The 3-D replay: the frame tree, the TCP, the socket and plug as boxes, the wrist camera as a pinhole."""
    for name, track in scene.frames.items():
        entity = scene.entity(name)
        rec.log(entity, rr.TransformAxes3D(FRAME_AXIS_M), static=True)
        if track.fixed:
            rec.log(entity, rr.Transform3D(translation=track.translations[-1],
                                           quaternion=rr.Quaternion(xyzw=track.quats_xyzw[-1])), static=True)
        else:
            rec.send_columns(entity, indexes=[_times(track.stamps_ns)], columns=rr.Transform3D.columns(
                translation=track.translations, quaternion=track.quats_xyzw))
    tcp = episode.series.get("tcp_pose")
    if "gripper" not in scene.frames and tcp is not None:
        rec.log("world/gripper", rr.TransformAxes3D(FRAME_AXIS_M), static=True)
        rec.send_columns("world/gripper", indexes=[_times(tcp.stamps_ns)],
                         columns=rr.Transform3D.columns(translation=tcp.values))
    _log_boxes(rec, episode, scene)
    wrist = episode.images.get("wrist_image")
    info = scene.camera_info
    if wrist is None or info is None or "wrist_camera" not in scene.frames:
        return
    poses = [scene.world_pose("wrist_camera", int(stamp)) for stamp in wrist.stamps_ns]
    rec.send_columns("camera", indexes=[_times(wrist.stamps_ns)], columns=rr.Transform3D.columns(
        translation=[t for t, _ in poses], quaternion=[_quat_xyzw(r) for _, r in poses]))
    rec.log("camera/wrist", rr.Pinhole(image_from_camera=np.asarray(info.k, dtype=float).reshape(3, 3),
                                       resolution=[int(info.width), int(info.height)],
                                       image_plane_distance=IMAGE_PLANE_M), static=True)


def _log_boxes(rec: rr.RecordingStream, episode: Episode, scene: SceneFrames) -> None:
    """The plug housing (its frame at the tip) and the socket's cavity (its frame at the mouth), from the spec."""
    spec = episode.metadata.get("connector_spec")
    if not isinstance(spec, dict):
        return
    mm = 1e-3
    width, depth, height = (spec["housing_width_mm"] * mm, spec["housing_depth_mm"] * mm,
                            spec["housing_height_mm"] * mm)
    clearance, mating = spec["clearance_mm"] * mm, spec["mating_depth_mm"] * mm
    to_rgb = lambda rgba: [int(round(255 * c)) for c in rgba[:3]]  # noqa: E731
    if "plug" in scene.frames:
        rec.log(f"{scene.entity('plug')}/housing", rr.Boxes3D(
            centers=[[0, 0, height / 2]], half_sizes=[[width / 2, depth / 2, height / 2]],
            colors=[to_rgb(spec["housing_rgba"])], fill_mode="solid", labels=[str(spec.get("name", "plug"))]),
            static=True)
    if "socket" in scene.frames:
        rec.log(f"{scene.entity('socket')}/cavity", rr.Boxes3D(
            centers=[[0, 0, -mating / 2]], half_sizes=[[width / 2 + clearance, depth / 2 + clearance, mating / 2]],
            colors=[to_rgb(spec["socket_rgba"])], labels=["socket"]), static=True)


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
