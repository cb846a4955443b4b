"""Recording a running episode into an MCAP file, as an observer of ``cdp_sim.rollout.run_episode``."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

import cdp_data
from cdp_data import ros2
from cdp_data.mcap_writer import EPISODE_METADATA, FORMAT_VERSION, EpisodeWriter, metadata_strings
from cdp_sim.connectors import ConnectorSpec
from cdp_sim.rollout import EpisodeResult, Transition
from cdp_sim.sensors import TACTILE_FINGERS
from cdp_sim.tomlconfig import dataclass_to_dict, table_digest

JPEG_QUALITY = 90


def stamp_ns(time_s: float) -> int:
    return ros2.STAMP_BASE_NS + int(round(time_s * 1e9))


def optical_quat_wxyz(camera_quat_wxyz) -> list[float]:
    """A MuJoCo camera's rotation (looking along -z, y up) as ROS's optical frame (z forward, y down): turned
    half a turn about its x axis."""
    w, x, y, z = (float(v) for v in camera_quat_wxyz)
    return [-x, w, z, -y]


def encode_rgb(image: np.ndarray, fmt: str) -> bytes:
    ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]) if fmt == "jpeg" else (".png", [])
    ok, buf = cv2.imencode(ext, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"could not encode a {image.shape} image as {fmt}")
    return buf.tobytes()


class EpisodeRecorder:
    """Writes observations and the simulator's ground truth at the policy rate, the wrench and TCP at the
    controller rate, the commanded increments and (for the demonstrator) the phase; episode facts go into a
    metadata record.

    ``driver_digest`` identifies everything the driver reported about itself and ``finish``'s
    ``connector`` the full connector spec: a resumed collection compares both with its own."""

    def __init__(self, path: str | Path, driver: str, driver_config_hash: str = "",
                 thresholds: dict | None = None, driver_config: dict | None = None,
                 flush_interval_s: float = 1.0, driver_digest: str = ""):
        self.writer = EpisodeWriter(path, flush_interval_s=flush_interval_s)
        self.driver = driver
        self.driver_config_hash = driver_config_hash
        self.driver_digest = driver_digest
        self.thresholds = thresholds or {}
        self.driver_config = driver_config or {}
        self._reset_info: dict = {}
        self._last_stamp_ns = 0

    def on_reset(self, obs: dict, info: dict) -> None:
        self._reset_info = info
        t = stamp_ns(info["time_s"])
        self._write_fixed_frames(info, t)
        self._write_observation(obs, t)
        self._write_ground_truth(info, t)
        self._write_moving_frames(obs, info, t)
        self.writer.write("wrench", ros2.wrench_stamped(t, "ft_sensor", obs["wrench"]), t)
        self.writer.write("tcp_pose", ros2.pose_stamped(t, "world", obs["tcp_pos"]), t)

    def on_step(self, step: Transition) -> None:
        w = self.writer
        t = stamp_ns(step.info["time_s"])
        w.write("action", ros2.vector3_stamped(t, "world", step.action), t)
        w.write("phase", ros2.string(step.phase), t)
        info = step.next_info
        for time_s, wrench, tcp in zip(info["sample_times_s"], info["wrench_samples"], info["tcp_samples"],
                                       strict=True):
            ts = stamp_ns(float(time_s))
            w.write("wrench", ros2.wrench_stamped(ts, "ft_sensor", wrench), ts)
            w.write("tcp_pose", ros2.pose_stamped(ts, "world", tcp), ts)
        observed = stamp_ns(info["time_s"])
        self._write_observation(step.next_obs, observed)
        self._write_ground_truth(info, observed)
        self._write_moving_frames(step.next_obs, info, observed)

    def _write_observation(self, obs: dict, t: int) -> None:
        w = self.writer
        wrist = encode_rgb(obs["wrist_rgb"], "jpeg")
        w.write("wrist_image", ros2.compressed_image(t, "wrist_camera", "jpeg", wrist), t)
        for side in TACTILE_FINGERS:
            w.write(f"tactile_{side}_image", ros2.compressed_image(
                t, f"tactile_{side}", "png", encode_rgb(obs[f"tactile_{side}"], "png")), t)
            w.write(f"tactile_{side}_depth", ros2.float_image(t, f"tactile_{side}", obs[f"tactile_{side}_depth"]), t)
        w.write("target_pose", ros2.pose_stamped(t, "world", obs["target_pos"]), t)
        camera = self._reset_info.get("sensor_frames", {}).get("wrist_camera")
        if camera is not None:
            height, width = obs["wrist_rgb"].shape[:2]
            w.write("wrist_camera_info", ros2.camera_info(t, "wrist_camera", width, height, camera["fovy_deg"]), t)
        self._last_stamp_ns = t

    def _write_fixed_frames(self, info: dict, t: int) -> None:
        """The frames that do not move (``cdp_data.topics.FRAMES``), from the simulator's socket and sensor poses."""
        sensors = info.get("sensor_frames")
        if sensors is None:
            return
        fixed = [ros2.transform_stamped(t, "world", "socket", [*info["privileged"]["socket_xy_m"], 0.0])]
        for frame, key in (("ft_sensor", "ft"), ("tactile_left", "pad_left"), ("tactile_right", "pad_right")):
            pose = sensors[key]
            fixed.append(ros2.transform_stamped(t, "gripper", frame, pose["position_m"], pose["quat_wxyz"]))
        camera = sensors["wrist_camera"]
        fixed.append(ros2.transform_stamped(t, "gripper", "wrist_camera", camera["position_m"],
                                            optical_quat_wxyz(camera["quat_wxyz"])))
        self.writer.write("tf_static", ros2.tf_message(fixed), t)

    def _write_moving_frames(self, obs: dict, info: dict, t: int) -> None:
        moving = [ros2.transform_stamped(t, "world", "gripper", obs["tcp_pos"])]
        truth = info.get("privileged", {})
        if "plug_in_gripper_m" in truth:
            moving.append(ros2.transform_stamped(t, "gripper", "plug", truth["plug_in_gripper_m"],
                                                 truth["plug_in_gripper_quat_wxyz"]))
        self.writer.write("tf", ros2.tf_message(moving), t)

    def _write_ground_truth(self, info: dict, t: int) -> None:
        """The simulator's privileged truth that training may use as a target (never a policy input); each stream
        only where the simulator models what it holds (the latch, a grasp that can slip)."""
        w = self.writer
        truth = info.get("privileged", {})
        if "plug_in_gripper_m" in truth:
            w.write("plug_in_hand", ros2.pose_stamped(t, "gripper", truth["plug_in_gripper_m"],
                                                      truth["plug_in_gripper_quat_wxyz"]), t)
        if "latched" in info:
            w.write("latch", ros2.boolean(info["latched"]), t)
        if "slip_m" in truth:
            across, along = truth["slip_m"]  # over the pad surface: the gripper's x and z
            w.write("grasp_slip", ros2.vector3_stamped(t, "gripper", [across, 0.0, along]), t)
            w.write("grasp_slip_force", ros2.float64(truth["grasp_slip_force_n"]), t)

    def finish(self, result: EpisodeResult, sim_config, connector: ConnectorSpec | None = None) -> Path:
        info = self._reset_info
        sim_table = dataclass_to_dict(sim_config)
        spec = {}
        if connector is not None:
            table = dataclass_to_dict(connector)
            spec = {"connector_spec": table, "connector_digest": table_digest(table)}
        facts = {
            "format_version": FORMAT_VERSION,
            "package_version": cdp_data.__version__,
            "connector": result.connector,
            "seed": str(result.seed),
            "randomization": info.get("draw", {}),
            "driver": self.driver,
            "driver_config_hash": self.driver_config_hash,
            "driver_digest": self.driver_digest,
            "outcome": "success" if result.success else "failure",
            "termination_reason": result.termination_reason,
            "duration_s": f"{result.duration_s:.4f}",
            "thresholds": self.thresholds,
            "driver_config": self.driver_config,
            # z_th of the paper's insertion phase: the TCP height at which this plug is fully mated.
            "mated_tcp_z_m": info.get("privileged", {}).get("mated_tcp_z_m"),
            # Every rollout's, a policy's as well as a demo's: how deep contacts sank in, the largest forces.
            "max_penetration_m": result.max_penetration_m,
            "max_wall_penetration_m": result.max_wall_penetration_m,
            "peak_fz_n": result.peak_fz_n,
            "peak_lateral_force_n": result.peak_lateral_force_n,
            **({"latched": result.latched} if sim_config.latch.detent_force_n > 0 else {}),
            "sim_config": sim_table,
            "sim_config_hash": table_digest(sim_table),
            **spec,
        }
        # Also as messages at the episode's end, which survive conversion to a rosbag2 folder (metadata does not).
        end = self._last_stamp_ns
        self.writer.write("outcome", ros2.string(facts["outcome"]), end)
        self.writer.write("episode_metadata", ros2.string(json.dumps(metadata_strings(facts))), end)
        self.writer.add_metadata(EPISODE_METADATA, facts)
        return self.writer.finish()
