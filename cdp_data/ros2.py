"""ROS 2 message types for episode files: schema text and CDR encoding from rosbags' typestore.

Writing uses rosbags (its standard message definitions give schema text with every nested type);
reading uses mcap-ros2-support's decoder, so each side is checked by an independent implementation.
"""

from __future__ import annotations

from functools import cache

import numpy as np
from rosbags.typesys import Stores, get_typestore

STAMP_BASE_NS = 1_700_000_000 * 10**9  # sim time 0 → a fixed wall-clock epoch, so files are reproducible

# What rosbag2 records for a reliable, volatile, keep-last publisher; ROS 2 tools expect the key.
OFFERED_QOS_PROFILES = """- history: 1
  depth: 10
  reliability: 1
  durability: 2
  deadline:
    sec: 9223372036
    nsec: 854775807
  lifespan:
    sec: 9223372036
    nsec: 854775807
  liveliness: 1
  liveliness_lease_duration:
    sec: 9223372036
    nsec: 854775807
  avoid_ros_namespace_conventions: false"""


@cache
def typestore():
    return get_typestore(Stores.ROS2_HUMBLE)


@cache
def schema_text(msgtype: str) -> str:
    """The ros2msg schema: the type's definition followed by every nested definition."""
    text, _ = typestore().generate_msgdef(msgtype, ros_version=2)
    return text


def _types():
    return typestore().types


def header(stamp_ns: int, frame_id: str):
    t = _types()
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9,
                                                                           nanosec=stamp_ns % 10**9),
                                    frame_id=frame_id)


def compressed_image(stamp_ns: int, frame_id: str, fmt: str, data: bytes):
    return _types()["sensor_msgs/msg/CompressedImage"](header=header(stamp_ns, frame_id), format=fmt,
                                                       data=np.frombuffer(data, dtype=np.uint8))


def float_image(stamp_ns: int, frame_id: str, image: np.ndarray):
    image = np.ascontiguousarray(image, dtype="<f4")
    h, w = image.shape
    return _types()["sensor_msgs/msg/Image"](header=header(stamp_ns, frame_id), height=h, width=w,
                                             encoding="32FC1", is_bigendian=0, step=4 * w,
                                             data=image.view(np.uint8).ravel())


def wrench_stamped(stamp_ns: int, frame_id: str, wrench: np.ndarray):
    t = _types()
    v = t["geometry_msgs/msg/Vector3"]
    w = [float(x) for x in wrench]
    return t["geometry_msgs/msg/WrenchStamped"](
        header=header(stamp_ns, frame_id),
        wrench=t["geometry_msgs/msg/Wrench"](force=v(x=w[0], y=w[1], z=w[2]), torque=v(x=w[3], y=w[4], z=w[5])))


def pose_stamped(stamp_ns: int, frame_id: str, position: np.ndarray, quat_wxyz=(1.0, 0.0, 0.0, 0.0)):
    t = _types()
    p = [float(x) for x in position]
    w, x, y, z = (float(v) for v in quat_wxyz)
    return t["geometry_msgs/msg/PoseStamped"](
        header=header(stamp_ns, frame_id),
        pose=t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                                         orientation=t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)))


def vector3_stamped(stamp_ns: int, frame_id: str, vector: np.ndarray):
    t = _types()
    v = [float(x) for x in vector]
    return t["geometry_msgs/msg/Vector3Stamped"](header=header(stamp_ns, frame_id),
                                                 vector=t["geometry_msgs/msg/Vector3"](x=v[0], y=v[1], z=v[2]))


def transform_stamped(stamp_ns: int, parent: str, child: str, position, quat_wxyz=(1.0, 0.0, 0.0, 0.0)):
    t = _types()
    p = [float(x) for x in position]
    w, x, y, z = (float(v) for v in quat_wxyz)
    return t["geometry_msgs/msg/TransformStamped"](
        header=header(stamp_ns, parent), child_frame_id=child,
        transform=t["geometry_msgs/msg/Transform"](translation=t["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
                                                   rotation=t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)))


def tf_message(transforms: list):
    return _types()["tf2_msgs/msg/TFMessage"](transforms=transforms)


def camera_info(stamp_ns: int, frame_id: str, width: int, height: int, fovy_deg: float):
    """A distortion-free pinhole of square pixels with the principal point at the image centre (a MuJoCo camera)."""
    t = _types()
    f = height / 2 / np.tan(np.deg2rad(fovy_deg) / 2)
    cx, cy = width / 2, height / 2
    return t["sensor_msgs/msg/CameraInfo"](
        header=header(stamp_ns, frame_id), height=height, width=width, distortion_model="plumb_bob",
        d=np.zeros(5), k=np.array([f, 0, cx, 0, f, cy, 0, 0, 1], dtype=np.float64),
        r=np.eye(3).ravel(), p=np.array([f, 0, cx, 0, 0, f, cy, 0, 0, 0, 1, 0], dtype=np.float64),
        binning_x=0, binning_y=0,
        roi=t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def string(text: str):
    return _types()["std_msgs/msg/String"](data=text)


def boolean(value: bool):
    return _types()["std_msgs/msg/Bool"](data=bool(value))


def float64(value: float):
    return _types()["std_msgs/msg/Float64"](data=float(value))


def serialize(message) -> bytes:
    return bytes(typestore().serialize_cdr(message, message.__msgtype__))
