"""Recording a running episode into an MCAP file, as an observer of ``cdp_sim.rollout.run_episode``."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

import cdp_data
from cdp_data import ros2
from cdp_data.mcap_writer import EPISODE_METADATA, FORMAT_VERSION, EpisodeWriter
from cdp_sim.connectors import ConnectorSpec
from cdp_sim.rollout import EpisodeResult, Transition
from cdp_sim.tomlconfig import dataclass_to_dict, table_digest

JPEG_QUALITY = 90


def stamp_ns(time_s: float) -> int:
    return ros2.STAMP_BASE_NS + int(round(time_s * 1e9))


def encode_rgb(image: np.ndarray, fmt: str) -> bytes:
    ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]) if fmt == "jpeg" else (".png", [])
    ok, buf = cv2.imencode(ext, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"could not encode a {image.shape} image as {fmt}")
    return buf.tobytes()


class EpisodeRecorder:
    """Writes observations at the policy rate, the wrench and TCP at the controller rate, the commanded
    increments and (for the demonstrator) the phase; episode facts go into a metadata record.

    ``controller_digest`` identifies everything the controller reported about itself and ``finish``'s
    ``connector`` the full connector spec: a resumed collection compares both with its own."""

    def __init__(self, path: str | Path, controller: str, controller_config_hash: str = "",
                 thresholds: dict | None = None, controller_config: dict | None = None,
                 flush_interval_s: float = 1.0, controller_digest: str = ""):
        self.writer = EpisodeWriter(path, flush_interval_s=flush_interval_s)
        self.controller = controller
        self.controller_config_hash = controller_config_hash
        self.controller_digest = controller_digest
        self.thresholds = thresholds or {}
        self.controller_config = controller_config or {}
        self._reset_info: dict = {}

    def on_reset(self, obs: dict, info: dict) -> None:
        self._reset_info = info
        t = stamp_ns(info["time_s"])
        self._write_observation(obs, t)
        self._write_ground_truth(info, t)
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

    def _write_observation(self, obs: dict, t: int) -> None:
        w = self.writer
        wrist = encode_rgb(obs["wrist_rgb"], "jpeg")
        w.write("wrist_image", ros2.compressed_image(t, "wrist_camera", "jpeg", wrist), t)
        for side in ("left", "right"):
            w.write(f"tactile_{side}_image", ros2.compressed_image(
                t, f"tactile_{side}", "png", encode_rgb(obs[f"tactile_{side}"], "png")), t)
            w.write(f"tactile_{side}_depth", ros2.float_image(t, f"tactile_{side}", obs[f"tactile_{side}_depth"]), t)
        w.write("target_pose", ros2.pose_stamped(t, "world", obs["target_pos"]), t)

    def _write_ground_truth(self, info: dict, t: int) -> None:
        """The simulator's privileged truth that training may use as a target (never a policy input)."""
        truth = info.get("privileged", {})
        if "plug_in_gripper_m" in truth:
            self.writer.write("plug_in_hand", ros2.pose_stamped(t, "gripper", truth["plug_in_gripper_m"],
                                                                truth["plug_in_gripper_quat_wxyz"]), t)

    def finish(self, result: EpisodeResult, sim_config, connector: ConnectorSpec | None = None) -> Path:
        info = self._reset_info
        sim_table = dataclass_to_dict(sim_config)
        spec = {}
        if connector is not None:
            table = dataclass_to_dict(connector)
            spec = {"connector_spec": table, "connector_digest": table_digest(table)}
        self.writer.add_metadata(EPISODE_METADATA, {
            "format_version": FORMAT_VERSION,
            "package_version": cdp_data.__version__,
            "connector": result.connector,
            "seed": str(result.seed),
            "randomization": info.get("draw", {}),
            "controller": self.controller,
            "controller_config_hash": self.controller_config_hash,
            "controller_digest": self.controller_digest,
            "outcome": "success" if result.success else "failure",
            "termination_reason": result.termination_reason,
            "duration_s": f"{result.duration_s:.4f}",
            "thresholds": self.thresholds,
            "controller_config": self.controller_config,
            # z_th of the paper's insertion phase: the TCP height at which this plug is fully mated.
            "mated_tcp_z_m": info.get("privileged", {}).get("mated_tcp_z_m"),
            "sim_config": sim_table,
            "sim_config_hash": table_digest(sim_table),
            **spec,
        })
        return self.writer.finish()
