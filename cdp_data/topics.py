"""The topic contract: which streams an episode has, under which ROS 2 names, types and conventions.

A sim log uses the default names. A real robot's bag with other names, raw ``sensor_msgs/msg/Image``
instead of JPEG, another wrench rate, or other axes and units is read through a topic map (TOML)::

    [topics.wrist_image]
    topic = "/camera/color/image_raw"      # sensor_msgs/msg/Image, rgb8/bgr8/mono8 are accepted
    [topics.wrench]
    topic = "/ati/ft"
    axes = ["x", "-y", "-z"]               # the sensor's z points down: its -z is the contract's +z
    [topics.tcp_pose]
    topic = "/robot/tcp"
    units = "mm"

``axes[i]`` names the recorded axis, with an optional sign, that becomes the contract's axis i (x, y,
z); the reader applies the mapping and the units, so every later stage sees the contract's
conventions. The table is in docs/topics.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cdp_data.errors import TopicMapError
from cdp_sim.errors import ConfigError
from cdp_sim.tomlconfig import read_toml

IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
AXES = ("x", "y", "z")
LENGTH_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
FORCE_UNITS = {"N": 1.0, "mN": 0.001}
TORQUE_UNITS = {"N m": 1.0, "N mm": 0.001, "mN m": 0.001}


@dataclass(frozen=True)
class TopicSpec:
    key: str  # the stream's name in the contract
    topic: str  # default ROS 2 topic name
    types: tuple[str, ...]  # accepted message types, the first is what sim logs write
    rate: str  # "policy", "controller" or "event"
    required: bool
    description: str


CONTRACT: dict[str, TopicSpec] = {s.key: s for s in (
    TopicSpec("wrist_image", "/wrist_camera/image/compressed", IMAGE_TYPES, "policy", True,
              "wrist RGB camera, JPEG"),
    TopicSpec("tactile_left_image", "/tactile/left/image/compressed", IMAGE_TYPES, "policy", False,
              "left GelSight pad, PNG (lossless: o(t) - o(0) would amplify JPEG artefacts)"),
    TopicSpec("tactile_right_image", "/tactile/right/image/compressed", IMAGE_TYPES, "policy", False,
              "right GelSight pad, PNG"),
    TopicSpec("tactile_left_depth", "/tactile/left/depth", ("sensor_msgs/msg/Image",), "policy", False,
              "left gel indentation, 32FC1, metres"),
    TopicSpec("tactile_right_depth", "/tactile/right/depth", ("sensor_msgs/msg/Image",), "policy", False,
              "right gel indentation, 32FC1, metres"),
    TopicSpec("wrench", "/ft_sensor/wrench", ("geometry_msgs/msg/WrenchStamped",), "controller", True,
              "wrist F/T, tared; +Fz = plug pushed up; N and N m"),
    TopicSpec("tcp_pose", "/tcp_pose", ("geometry_msgs/msg/PoseStamped",), "controller", True,
              "measured tool centre point, world frame, m"),
    TopicSpec("target_pose", "/target_pose", ("geometry_msgs/msg/PoseStamped",), "policy", False,
              "virtual end-effector target of the hybrid controller after the step's increment"),
    TopicSpec("action", "/action", ("geometry_msgs/msg/Vector3Stamped",), "policy", False,
              "commanded (dx, dy, dz) increment to the virtual target, m"),
    TopicSpec("phase", "/demonstrator/phase", ("std_msgs/msg/String",), "policy", False,
              "scripted demonstrator's phase (no header: stamped by log time)"),
    TopicSpec("plug_in_hand", "/sim/plug_in_hand", ("geometry_msgs/msg/PoseStamped",), "policy", False,
              "sim ground truth, absent from real bags: the plug tip's pose in the gripper frame, m"),
    TopicSpec("latch", "/sim/latch", ("std_msgs/msg/Bool",), "policy", False,
              "sim ground truth, only where the simulator models a latch: whether it has clicked in (no header: "
              "stamped by log time)"),
    TopicSpec("grasp_slip", "/sim/grasp/slip", ("geometry_msgs/msg/Vector3Stamped",), "policy", False,
              "sim ground truth, only where the grasp can slip: how far the housing has slid over the gels since "
              "the grasp, in the gripper frame (x across the pads, z along the finger, y = 0), m"),
    TopicSpec("grasp_slip_force", "/sim/grasp/slip_force", ("std_msgs/msg/Float64",), "policy", False,
              "sim ground truth, only where the grasp can slip: the force along the pads at which the housing "
              "slips over the gels (friction x the episode's grip force, both pads), N (no header: stamped by log "
              "time)"),
)}

# Streams a robot's bag may carry and a sim log never writes.
ROBOT_STREAMS: dict[str, TopicSpec] = {s.key: s for s in (
    TopicSpec("outcome", "/episode/outcome", ("std_msgs/msg/String", "std_msgs/msg/Bool"), "event", False,
              "the episode's outcome as the robot or its operator judged it: 'success'/'failure' (String) or "
              "true/false (Bool); the last message counts (no header: stamped by log time)"),
)}
STREAMS: dict[str, TopicSpec] = {**CONTRACT, **ROBOT_STREAMS}

# What a sim log also writes for the tools users already use and the episode reader may ignore: the frame tree for
# Foxglove's 3-D panel and Rerun, the camera's intrinsics, and the episode's facts as a message (rosbags-convert drops
# MCAP metadata records). A sim log writes the outcome stream above too, at its end.
VIEWER_STREAMS: dict[str, TopicSpec] = {s.key: s for s in (
    TopicSpec("tf_static", "/tf_static", ("tf2_msgs/msg/TFMessage",), "event", False,
              "the frames that do not move in an episode (FRAMES), once at its start"),
    TopicSpec("tf", "/tf", ("tf2_msgs/msg/TFMessage",), "policy", False,
              "the frames that move (FRAMES), at each observation"),
    TopicSpec("wrist_camera_info", "/wrist_camera/camera_info", ("sensor_msgs/msg/CameraInfo",), "policy", False,
              "the wrist camera's intrinsics (pinhole, no distortion), with each image"),
    TopicSpec("episode_metadata", "/episode/metadata", ("std_msgs/msg/String",), "event", False,
              "the episode's facts (the contactdp.episode metadata record) as one JSON object, at its end"),
)}
WRITTEN_STREAMS: dict[str, TopicSpec] = {**STREAMS, **VIEWER_STREAMS}


@dataclass(frozen=True)
class FrameSpec:
    name: str
    parent: str | None
    moves: bool  # on /tf (else /tf_static)
    description: str


# The frame tree of a sim log, in ROS names: every message's header.frame_id is one of these.
FRAMES: dict[str, FrameSpec] = {f.name: f for f in (
    FrameSpec("world", None, False, "z = 0 at the socket mouth, z up"),
    FrameSpec("socket", "world", False, "the socket's centre at its mouth (the episode's drawn offset)"),
    FrameSpec("gripper", "world", True, "the TCP, midway between the pads; the measured TCP pose (/tcp_pose)"),
    FrameSpec("ft_sensor", "gripper", False, "the wrist F/T sensor at the flange; the wrench's frame"),
    FrameSpec("wrist_camera", "gripper", False, "the wrist camera, optical convention (z forward, x right, y down)"),
    FrameSpec("tactile_left", "gripper", False, "the left pad's gel surface centre, +y into the gel"),
    FrameSpec("tactile_right", "gripper", False, "the right pad's gel surface centre, +y into the gel"),
    FrameSpec("plug", "gripper", True, "the plug tip (sim truth, as /sim/plug_in_hand)"),
)}

# The vectors of each numeric stream, three components each, with the units they may be recorded in.
_VECTOR_PARTS: dict[str, tuple[tuple[str, dict[str, float]], ...]] = {
    "wrench": (("force", FORCE_UNITS), ("torque", TORQUE_UNITS)),
    **{key: (("position", LENGTH_UNITS),) for key in ("tcp_pose", "target_pose", "plug_in_hand")},
    "action": (("increment", LENGTH_UNITS),),
    "grasp_slip": (("slip", LENGTH_UNITS),),
}


@dataclass(frozen=True)
class VectorMapping:
    """One recorded 3-vector onto the contract's: ``axes[i]`` (``"x"``, ``"-z"``, …) becomes axis i, times
    ``scale`` into the contract's units."""

    axes: tuple[str, str, str] = AXES
    scale: float = 1.0

    @property
    def is_identity(self) -> bool:
        return self.axes == AXES and self.scale == 1.0

    def apply(self, values: np.ndarray) -> np.ndarray:
        columns = [AXES.index(a.lstrip("+-")) for a in self.axes]
        signs = np.array([-1.0 if a.startswith("-") else 1.0 for a in self.axes])
        return values[:, columns] * signs * self.scale + 0.0  # + 0.0: no -0.0 from a flipped sign


@dataclass(frozen=True)
class TopicMap:
    """Contract key → the topic name used in a particular file (one topic feeds one stream), and how the
    numeric streams' axes and units map onto the contract's."""

    topics: dict[str, str]
    source: str = "default"
    mappings: dict[str, tuple[VectorMapping, ...]] = field(default_factory=dict)  # per stream, one per 3-vector
    units: dict[str, tuple[str, ...]] = field(default_factory=dict)  # per stream, as the file gave them

    def __post_init__(self) -> None:
        reader: dict[str, str] = {}
        for key, topic in self.topics.items():
            if topic in reader:
                first = reader[topic]
                raise TopicMapError(self.source, f"streams '{first}'{_default_note(first, topic)} and '{key}'"
                                                 f"{_default_note(key, topic)} both read {topic}: a topic feeds one "
                                                 "stream, give one of them its own [topics.<stream>] topic")
            reader[topic] = key

    def topic(self, key: str) -> str:
        return self.topics[key]

    def key_for(self, topic: str) -> str | None:
        for key, name in self.topics.items():
            if name == topic:
                return key
        return None

    def to_contract(self, key: str, values: np.ndarray) -> np.ndarray:
        """A numeric stream's recorded values (n × 3 per vector) in the contract's axes and units."""
        mapping = self.mappings.get(key)
        if mapping is None:
            return values
        return np.hstack([m.apply(values[:, 3 * j:3 * j + 3]) for j, m in enumerate(mapping)])

    def describe(self, key: str) -> str:
        """How stream ``key`` is mapped, for a reader of ``cdp-inspect``'s output ("" when as recorded)."""
        mapping = self.mappings.get(key)
        if mapping is None or all(m.is_identity for m in mapping):
            return ""
        parts = [f"{name} ← recorded {','.join(m.axes)}, {unit}"
                 for (name, _), m, unit in zip(_VECTOR_PARTS[key], mapping, self.units[key], strict=True)]
        return "; ".join(parts)


def _default_note(key: str, topic: str) -> str:
    return " (by default)" if STREAMS[key].topic == topic else ""


DEFAULT_TOPIC_MAP = TopicMap({key: spec.topic for key, spec in STREAMS.items()})


def load_topic_map(path: str | Path) -> TopicMap:
    """Read a topic-map TOML file; anything wrong with it is a ``TopicMapError`` naming the file."""
    try:
        data = read_toml(path)
    except ConfigError as err:
        raise TopicMapError(path, err.problem) from None
    unknown = sorted(set(data) - {"topics"})
    if unknown:
        raise TopicMapError(path, f"unknown key '{unknown[0]}' (expected [topics.<stream>] tables)")
    return topic_map_from_tables(data.get("topics", {}), str(path))


def topic_map_from_tables(tables, source: str) -> TopicMap:
    """The topic map of ``[topics.<stream>]`` tables (from a topic-map or robot settings file ``source``)."""
    if not isinstance(tables, dict):
        raise TopicMapError(source, f"'topics' must hold one [topics.<stream>] table per stream, not {tables!r}")
    topics = dict(DEFAULT_TOPIC_MAP.topics)
    mappings, units = {}, {}
    for key, table in tables.items():
        if key not in STREAMS:
            raise TopicMapError(source, f"unknown stream 'topics.{key}' (known: {', '.join(STREAMS)})")
        if not isinstance(table, dict):
            raise TopicMapError(source, f"'topics.{key}' must be a table (topic = \"/…\" and the stream's fields)")
        unknown = sorted(set(table) - set(_fields(key)))
        if unknown:
            raise TopicMapError(source, f"unknown field 'topics.{key}.{unknown[0]}' (fields of {key}: "
                                        f"{', '.join(_fields(key))})")
        topic = table.get("topic", STREAMS[key].topic)
        if not isinstance(topic, str) or not topic.startswith("/") or any(c.isspace() for c in topic):
            raise TopicMapError(source, f"'topics.{key}.topic' = {topic!r} is not a ROS 2 topic name as a bag "
                                        "records it (absolute, e.g. '/ati/ft', without spaces)")
        topics[key] = topic
        if key in _VECTOR_PARTS:
            mappings[key], units[key] = _vector_mappings(source, key, table)
    return TopicMap(topics, source=source, mappings=mappings, units=units)


def _unit_field(key: str, part: str) -> str:
    return f"{part}_units" if key == "wrench" else "units"


def _axes_field(key: str, part: str) -> str:
    return "torque_axes" if part == "torque" else "axes"


def _fields(key: str) -> tuple[str, ...]:
    names = ["topic"]
    for part, _ in _VECTOR_PARTS.get(key, ()):
        names += [n for n in (_axes_field(key, part), _unit_field(key, part)) if n not in names]
    return tuple(names)


def _vector_mappings(source: str, key: str, table: dict) -> tuple[tuple[VectorMapping, ...], tuple[str, ...]]:
    mappings, units = [], []
    for part, known in _VECTOR_PARTS[key]:
        name = _axes_field(key, part)
        # A sensor's frame turns force and torque alike, so the torque follows the force unless told otherwise.
        axes = table.get(name, table.get("axes", list(AXES)))
        if not (isinstance(axes, list) and len(axes) == 3 and all(isinstance(a, str) for a in axes)
                and sorted(a.lstrip("+-") for a in axes) == list(AXES)
                and all(len(a) == 1 or (len(a) == 2 and a[0] in "+-") for a in axes)):
            raise TopicMapError(source, f"'topics.{key}.{name}' = {axes!r} must list x, y and z once each, in the "
                                        "order of the contract's axes, each with an optional sign: e.g. "
                                        "[\"x\", \"-y\", \"-z\"]")
        unit_name = _unit_field(key, part)
        unit = table.get(unit_name, next(iter(known)))
        if unit not in known:
            raise TopicMapError(source, f"'topics.{key}.{unit_name}' = {unit!r} is not one of "
                                        f"{', '.join(repr(u) for u in known)}")
        mappings.append(VectorMapping(tuple(axes), known[unit]))
        units.append(unit)
    return tuple(mappings), tuple(units)
