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

from dataclasses import dataclass, replace
from pathlib import Path

from cdp_data.errors import TopicMapError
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
    """Contract key → the topic name used in a particular file."""

    topics: dict[str, str]
    source: str = "default"

    def topic(self, key: str) -> str:
        return self.topics[key]

    def key_for(self, topic: str) -> str | None:
        for key, name in self.topics.items():
            if name == topic:
                return key
        return None


DEFAULT_TOPIC_MAP = TopicMap({key: spec.topic for key, spec in CONTRACT.items()})


def load_topic_map(path: str | Path) -> TopicMap:
    """Read a topic-map TOML file; unknown stream keys and fields are errors naming the file."""
    data = read_toml(path)
    unknown = sorted(set(data) - {"topics"})
    if unknown:
        raise TopicMapError(path, f"unknown key '{unknown[0]}' (expected [topics.<stream>] tables)")
    topics = dict(DEFAULT_TOPIC_MAP.topics)
    for key, table in data.get("topics", {}).items():
        if key not in CONTRACT:
            raise TopicMapError(path, f"unknown stream 'topics.{key}' (known: {', '.join(CONTRACT)})")
        if not isinstance(table, dict) or set(table) - {"topic"} or not isinstance(table.get("topic"), str):
            raise TopicMapError(path, f"'topics.{key}' must be a table with one string field 'topic'")
        topics[key] = table["topic"]
    return replace(DEFAULT_TOPIC_MAP, topics=topics, source=str(path))
