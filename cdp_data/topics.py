"""The topic contract: which streams an episode has, under which ROS 2 names and types.

A sim log uses the default names. A real robot's bag with other names, raw ``sensor_msgs/msg/Image``
instead of JPEG, or another wrench rate is read through a topic map (TOML)::

    [topics.wrist_image]
    topic = "/camera/color/image_raw"      # sensor_msgs/msg/Image, rgb8/bgr8/mono8 are accepted
    [topics.wrench]
    topic = "/ati/ft"

The table is in docs/topics.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cdp_data.errors import TopicMapError
from cdp_sim.errors import ConfigError
from cdp_sim.tomlconfig import read_toml

IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")


@dataclass(frozen=True)
class TopicSpec:
    key: str  # the stream's name in the contract
    topic: str  # default ROS 2 topic name
    types: tuple[str, ...]  # accepted message types, the first is what sim logs write
    rate: str  # "policy" or "controller"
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
)}


@dataclass(frozen=True)
class TopicMap:
    """Contract key → the topic name used in a particular file; one topic feeds one stream."""

    topics: dict[str, str]
    source: str = "default"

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


def _default_note(key: str, topic: str) -> str:
    return " (by default)" if CONTRACT[key].topic == topic else ""


DEFAULT_TOPIC_MAP = TopicMap({key: spec.topic for key, spec in CONTRACT.items()})


def load_topic_map(path: str | Path) -> TopicMap:
    """Read a topic-map TOML file; anything wrong with it is a ``TopicMapError`` naming the file."""
    try:
        data = read_toml(path)
    except ConfigError as err:
        raise TopicMapError(path, err.problem) from None
    unknown = sorted(set(data) - {"topics"})
    if unknown:
        raise TopicMapError(path, f"unknown key '{unknown[0]}' (expected [topics.<stream>] tables)")
    tables = data.get("topics", {})
    if not isinstance(tables, dict):
        raise TopicMapError(path, f"'topics' must hold one [topics.<stream>] table per stream, not {tables!r}")
    topics = dict(DEFAULT_TOPIC_MAP.topics)
    for key, table in tables.items():
        if key not in CONTRACT:
            raise TopicMapError(path, f"unknown stream 'topics.{key}' (known: {', '.join(CONTRACT)})")
        if not isinstance(table, dict) or set(table) - {"topic"} or not isinstance(table.get("topic"), str):
            raise TopicMapError(path, f"'topics.{key}' must be a table with one string field 'topic'")
        topic = table["topic"]
        if not topic.startswith("/") or any(c.isspace() for c in topic):
            raise TopicMapError(path, f"'topics.{key}.topic' = '{topic}' is not a ROS 2 topic name as a bag "
                                      "records it (absolute, e.g. '/ati/ft', without spaces)")
        topics[key] = topic
    return TopicMap(topics, source=str(path))
