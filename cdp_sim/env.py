"""The connector-insertion task as a gymnasium environment.

Actions are (dx, dy, dz) increments in metres to the hybrid controller's virtual target, one per
policy step; between them the controller and the F/T run at ``controller_rate_hz``. Observations
are what the real cell sees: wrist RGB, both tactile pads (image and gel indentation), the tared
wrist wrench, the measured TCP position and the virtual target. ``info["privileged"]`` carries
the sim-only truth (aligned pose, socket position, the plug's pose in hand and, where the grasp can
slip, how far it has slipped and the force at which it slips) for the scripted demonstrator, for tests,
for recorded ground truth and for auxiliary training targets.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np

from cdp_sim.config import SimConfig
from cdp_sim.connectors import ConnectorSpec, load_connector
from cdp_sim.controller import HybridController
from cdp_sim.latch import Latch
from cdp_sim.scene import build_scene_xml, scene_layout
from cdp_sim.sensors import TACTILE_FINGERS, ForceTorqueSensor, TactilePad, WristCamera

TERMINATION_REASONS = ("success", "safety_xy", "force_limit", "lateral_force_limit", "timeout")


@dataclass(frozen=True)
class EpisodeDraw:
    """Everything randomized for one episode, drawn from its seed."""

    socket_offset_m: tuple[float, float]
    grasp_across_m: float  # plug shifted along the pad surface (x)
    grasp_along_m: float  # plug sits this much higher (+) or lower (-) in the fingers
    grasp_tilt_rad: float  # in-hand rotation about the pad normal (y)
    light_scale: float
    colour_shift: tuple[float, float, float]
    housing_brightness: float = 1.0
    grip_force_scale: float = 1.0  # grip force over the nominal one
    bench_brightness: float = 1.0

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _drawn_if_ranged(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    """A value in [low, high], drawn only where the range is one."""
    low, high = bounds
    return float(rng.uniform(low, high)) if high > low else low


class InsertionEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, connector: str | Path | ConnectorSpec = "te_mini_umnl_6", config: SimConfig | None = None,
                 render_mode: str | None = None):
        self.spec_connector = connector if isinstance(connector, ConnectorSpec) else load_connector(connector)
        self.cfg = config or SimConfig()
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.cfg.controller.policy_rate_hz}
        self.layout = scene_layout(self.spec_connector, self.cfg)
        self.model = mujoco.MjModel.from_xml_string(build_scene_xml(self.spec_connector, self.cfg))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._ids = {
            "socket": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "socket"),
            "plug": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "plug"),
            "gripper": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "gripper"),
            "carriage": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "carriage"),
        }
        self._tilt_qadr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "plug_tilt")]
        slip_joints = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"plug_slip_{axis}") for axis in "xz"]
        self._slip_qadr = [m.jnt_qposadr[j] for j in slip_joints if j >= 0]
        self._nominal_plug_pos = m.body_pos[self._ids["plug"]].copy()
        self._nominal_light = m.light_diffuse.copy()
        self._nominal_rgba = m.geom_rgba.copy()
        self._bench_material = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, "bench")
        self._nominal_bench_rgba = m.mat_rgba[self._bench_material].copy()
        self._jittered_geoms = np.flatnonzero(np.isin(m.geom_bodyid, [self._ids["socket"], self._ids["plug"]]))
        self._carriage_origin = m.body_pos[self._ids["carriage"]].copy()
        self._pad_sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"pad_{side}") for side in TACTILE_FINGERS]
        self._nominal_pad_pos = m.site_pos[self._pad_sites].copy()
        self._slip_dofs = [m.jnt_dofadr[j] for j in slip_joints if j >= 0]
        self._nominal_slip_force = m.dof_frictionloss[self._slip_dofs].copy()

        self.camera = WristCamera(m, self.cfg.camera, self.cfg.noise.camera_std)
        self.pads = {side: TactilePad(m, f"pad_{side}", self.cfg.tactile, self.cfg.noise.tactile_std, pattern_seed=i)
                     for i, side in enumerate(TACTILE_FINGERS)}
        self.ft = ForceTorqueSensor(m, self.cfg.noise, self.cfg.noise.ft_cutoff_hz)
        self.controller = HybridController(self.cfg.controller, self._carriage_origin)
        self.latch = Latch(self.cfg.latch, self.layout.mating_depth_m, self.layout.pin_engagement_depth_m,
                           self.spec_connector.pin_count)
        self.observation_space = self._make_observation_space()
        a = self.cfg.controller.max_increment_m
        self.action_space = gym.spaces.Box(-a, a, shape=(3,), dtype=np.float32)
        self.draw: EpisodeDraw | None = None
        self._privileged: dict = {}
        self._time_s = 0.0
        self._last_obs: dict | None = None

    def _make_observation_space(self) -> gym.spaces.Dict:
        tc = self.cfg.tactile
        tactile_rgb = gym.spaces.Box(0, 255, (tc.height_px, tc.width_px, 3), np.uint8)
        tactile_depth = gym.spaces.Box(0.0, tc.gel_thickness_m, (tc.height_px, tc.width_px), np.float32)
        vec = lambda n: gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)  # noqa: E731
        return gym.spaces.Dict({
            "wrist_rgb": gym.spaces.Box(0, 255, self.camera.shape, np.uint8),
            **{f"tactile_{side}": tactile_rgb for side in TACTILE_FINGERS},
            **{f"tactile_{side}_depth": tactile_depth for side in TACTILE_FINGERS},
            "wrench": vec(6),
            "tcp_pos": vec(3),
            "target_pos": vec(3),
        })

    # ----------------------------------------------------------------- episode setup
    def _draw_episode(self, rng: np.random.Generator) -> EpisodeDraw:
        r = self.cfg.randomization
        return EpisodeDraw(
            socket_offset_m=tuple(rng.uniform(-r.socket_offset_xy_m, r.socket_offset_xy_m, 2).tolist()),
            grasp_across_m=float(rng.uniform(-r.grasp_offset_across_m, r.grasp_offset_across_m)),
            grasp_along_m=float(rng.uniform(-r.grasp_offset_along_m, r.grasp_offset_along_m)),
            grasp_tilt_rad=float(np.deg2rad(rng.uniform(-r.grasp_tilt_deg, r.grasp_tilt_deg))),
            light_scale=float(1.0 + rng.uniform(-r.light_jitter, r.light_jitter)),
            colour_shift=tuple(rng.uniform(-r.colour_jitter, r.colour_jitter, 3).tolist()),
            # Drawn last and only when randomized, so that the other draws and the noise keep their seeds.
            housing_brightness=_drawn_if_ranged(rng, r.housing_brightness),
            grip_force_scale=_drawn_if_ranged(rng, r.grip_force_scale),
            bench_brightness=_drawn_if_ranged(rng, r.bench_brightness),
        )

    def _apply_draw(self, draw: EpisodeDraw) -> None:
        m = self.model
        m.body_pos[self._ids["socket"]] = [*draw.socket_offset_m, 0.0]
        m.body_pos[self._ids["plug"]] = self._nominal_plug_pos + [draw.grasp_across_m, 0.0, draw.grasp_along_m]
        m.qpos_spring[self._tilt_qadr] = draw.grasp_tilt_rad
        # A firmer grip presses the housing deeper into both gels and holds it against more force.
        squeeze_m = self.cfg.tactile.squeeze_m
        m.site_pos[self._pad_sites] = self._nominal_pad_pos
        m.site_pos[self._pad_sites, 1] -= np.sign(self._nominal_pad_pos[:, 1]) * squeeze_m * (draw.grip_force_scale - 1)
        m.dof_frictionloss[self._slip_dofs] = self._nominal_slip_force * draw.grip_force_scale
        m.light_diffuse[:] = np.clip(self._nominal_light * draw.light_scale, 0, 1)
        m.geom_rgba[:] = self._nominal_rgba
        m.mat_rgba[self._bench_material, :3] = np.clip(self._nominal_bench_rgba[:3] * draw.bench_brightness, 0, 1)
        m.geom_rgba[self._jittered_geoms, :3] = np.clip(
            self._nominal_rgba[self._jittered_geoms, :3] * draw.housing_brightness + np.array(draw.colour_shift), 0, 1)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        self.draw = self._draw_episode(rng)
        self._apply_draw(self.draw)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._tilt_qadr] = self.draw.grasp_tilt_rad
        mujoco.mj_forward(m, d)
        self._grasped_pose = self._plug_in_gripper()  # the gels are unsheared as the grasp closes
        tcp = self._tcp_true()
        self.controller.reset(tcp)
        d.ctrl[:3] = self.controller.setpoint(1.0)
        self.ft.reset(rng, d)
        self._privileged = self._compute_privileged()

        self._max_penetration_m = 0.0
        self._max_wall_penetration_m = 0.0
        self.latch.reset()
        settle_ticks = max(int(round(self.cfg.task.settle_s * self.cfg.controller.controller_rate_hz)), 2)
        raw = np.array([self._advance_tick() for _ in range(settle_ticks)])
        self.ft.tare(self.ft.measure(raw[settle_ticks // 2:], rng))
        self._time_s = 0.0
        obs = self._observe(self.ft.measure(raw[-1], rng))
        info = {"time_s": 0.0, "success": False, "termination_reason": None, **self._latch_state(), "seed": seed,
                "draw": self.draw.as_dict(), "privileged": dict(self._privileged),
                "connector": self.spec_connector.name, "sensor_frames": self.sensor_frames()}
        return obs, info

    def sensor_frames(self) -> dict[str, dict]:
        """Where the F/T sensor (``ft``), the wrist camera and the tactile pads sit in the gripper frame (the TCP), as
        a robot's URDF gives them: position (m) and rotation (quaternion w, x, y, z; the camera's in MuJoCo's
        convention, looking along its -z with y up), and the camera's vertical field of view."""
        m = self.model
        ft = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ft")
        camera = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "wrist")
        frames = {"ft": (m.site_pos[ft], m.site_quat[ft]), "wrist_camera": (m.cam_pos[camera], m.cam_quat[camera])}
        frames |= {f"pad_{side}": (m.site_pos[site], m.site_quat[site])
                   for side, site in zip(TACTILE_FINGERS, self._pad_sites, strict=True)}
        out = {name: {"position_m": pos.tolist(), "quat_wxyz": quat.tolist()} for name, (pos, quat) in frames.items()}
        out["wrist_camera"]["fovy_deg"] = float(m.cam_fovy[camera])
        return out

    def _tcp_true(self) -> np.ndarray:
        return self.data.xpos[self._ids["gripper"]].copy()

    def _plug_in_gripper(self) -> tuple[np.ndarray, np.ndarray]:
        """The plug's (position, rotation) in the gripper frame."""
        d, g, p = self.data, self._ids["gripper"], self._ids["plug"]
        rot_g = d.xmat[g].reshape(3, 3)
        return rot_g.T @ (d.xpos[p] - d.xpos[g]), rot_g.T @ d.xmat[p].reshape(3, 3)

    def _slip_m(self) -> np.ndarray:
        """How far the housing has slid over the gels since the grasp, in the gripper frame (3,)."""
        slip = np.zeros(3)
        if self._slip_qadr:
            slip[[0, 2]] = self.data.qpos[self._slip_qadr]
        return slip

    def _gel_displacement(self, points: np.ndarray) -> np.ndarray:
        """How far the gel surface touching the plug at world ``points`` (N, 3) has moved since the grasp: with
        the plug's material, less what the housing slid over the gel."""
        d, g, p = self.data, self._ids["gripper"], self._ids["plug"]
        local = (points - d.xpos[p]) @ d.xmat[p].reshape(3, 3)  # in the plug frame
        pos0, rot0 = self._grasped_pose
        rot_g = d.xmat[g].reshape(3, 3)
        return points - (d.xpos[g] + (pos0 + self._slip_m() + local @ rot0.T) @ rot_g.T)

    def _tip_true(self) -> np.ndarray:
        return self.data.xpos[self._ids["plug"]].copy()

    def _compute_privileged(self) -> dict:
        # The plug pivots about the TCP and must stand upright to mate, so the aligned pose is the
        # one that puts the *untilted* tip over the socket centre; where it slipped in hand, moves with it.
        tip_upright = self.model.body_pos[self._ids["plug"]] + self._slip_m()
        socket_xy = np.array(self.draw.socket_offset_m)
        aligned_xy = socket_xy - tip_upright[:2]
        mated_z = -self.layout.mating_depth_m - tip_upright[2]
        in_hand_pos, in_hand_rot = self._plug_in_gripper()
        in_hand_quat = np.empty(4)
        mujoco.mju_mat2Quat(in_hand_quat, in_hand_rot.ravel())
        truth = {"socket_xy_m": socket_xy.tolist(), "aligned_tcp_xy_m": aligned_xy.tolist(),
                 "mated_tcp_z_m": float(mated_z), "plug_tip_m": self._tip_true().tolist(),
                 "plug_in_gripper_m": in_hand_pos.tolist(), "plug_in_gripper_quat_wxyz": in_hand_quat.tolist()}
        if self._slip_dofs:  # only where the grasp can slip
            truth["slip_m"] = self._slip_m()[[0, 2]].tolist()
            truth["grasp_slip_force_n"] = float(self.model.dof_frictionloss[self._slip_dofs[0]])
        return truth

    def _latch_state(self) -> dict:
        """``latched``: whether the latch has clicked in, only where the simulator models one."""
        return {"latched": self.latch.latched} if self.latch.has_catch else {}

    # ----------------------------------------------------------------- stepping
    def step(self, action):
        d, rng, cfg = self.data, self.np_random, self.cfg
        tcp_measured = self._last_obs["tcp_pos"].astype(float)
        applied = self.controller.apply_increment(np.asarray(action, dtype=float), tcp_measured)
        ticks = cfg.ticks_per_action
        tick_dt = cfg.substeps_per_tick * cfg.physics.dt_s
        raw = np.empty((ticks, 6))
        tcp = np.empty((ticks, 3))
        times = np.empty(ticks)
        reason = None
        n = 0
        for n in range(1, ticks + 1):
            d.ctrl[:3] = self.controller.setpoint(n / ticks)
            raw[n - 1] = self._advance_tick()
            tcp[n - 1] = d.xpos[self._ids["gripper"]]
            times[n - 1] = self._time_s + n * tick_dt
            reason = self._termination(raw[n - 1], tcp[n - 1])
            if reason:
                break
        raw, tcp, times = raw[:n], tcp[:n], times[:n]
        self._time_s = float(times[-1])
        wrench = self.ft.measure(raw, rng)
        tcp_measured = tcp + rng.normal(0.0, cfg.noise.pose_std_m, tcp.shape)
        if reason is None and self._time_s >= cfg.task.t_max_s - 1e-9:
            reason = "timeout"
        obs = self._observe(wrench[-1], tcp_measured[-1])
        self._privileged = self._compute_privileged()
        success = reason == "success"
        info = {
            "time_s": self._time_s, "success": success, "termination_reason": reason,
            **self._latch_state(), "applied_action": applied.astype(np.float32),
            "sample_times_s": times, "wrench_samples": wrench.astype(np.float32),
            "tcp_samples": tcp_measured.astype(np.float32),
            "privileged": {**self._privileged, "max_penetration_m": self._max_penetration_m,
                           "max_wall_penetration_m": self._max_wall_penetration_m},
        }
        terminated = reason is not None and reason != "timeout"
        truncated = reason == "timeout"
        return obs, float(success), terminated, truncated, info

    def _advance_tick(self) -> np.ndarray:
        """One controller tick of physics; returns the F/T's filtered, noise-free wrench."""
        m, d, substeps = self.model, self.data, self.cfg.substeps_per_tick
        total = np.zeros(6)
        plug = self._ids["plug"]
        for _ in range(substeps):
            if self.latch.enabled:
                d.xfrc_applied[plug, 2] = self.latch.force_up_n(-float(d.xpos[plug, 2]))
            mujoco.mj_step(m, d)
            total += self.ft.instantaneous(d)
            if d.ncon:
                self._track_penetration()
        return self.ft.filter(total / substeps, substeps * self.cfg.physics.dt_s)

    def _track_penetration(self) -> None:
        """Deepest plug–socket penetration so far, overall and into side walls (normal within 60° of
        horizontal: the contacts through which a too-soft model would let a misaligned plug in)."""
        contacts, n = self.data.contact, self.data.ncon
        dist = contacts.dist[:n]
        deepest = -float(dist.min())
        self._max_penetration_m = max(self._max_penetration_m, deepest)
        if deepest <= self._max_wall_penetration_m:  # no wall contact can be deeper: skip, as this runs every step
            return
        lateral = np.abs(contacts.frame[:n, 2]) < 0.5
        if lateral.any():
            self._max_wall_penetration_m = max(self._max_wall_penetration_m, -float(dist[lateral].min()))

    def _termination(self, raw_wrench: np.ndarray, tcp: np.ndarray) -> str | None:
        task = self.cfg.task
        tip = self.data.xpos[self._ids["plug"]]
        socket_xy = self._privileged["socket_xy_m"]
        in_socket = abs(tip[0] - socket_xy[0]) < 1e-3 and abs(tip[1] - socket_xy[1]) < 1e-3
        if task.success == "latched":
            mated = self.latch.latched
        else:
            mated = tip[2] <= -self.layout.mating_depth_m + task.success_depth_margin_m
        if in_socket and mated:
            return "success"
        aligned = self._privileged["aligned_tcp_xy_m"]
        if abs(tcp[0] - aligned[0]) > task.safety_xy_m or abs(tcp[1] - aligned[1]) > task.safety_xy_m:
            return "safety_xy"
        true_wrench = raw_wrench + self.ft.bias - self.ft.offset  # tared, without the noise
        if abs(true_wrench[2]) > task.force_limit_n:
            return "force_limit"
        if np.hypot(true_wrench[0], true_wrench[1]) > task.lateral_force_limit_n:
            return "lateral_force_limit"
        return None

    def _observe(self, wrench: np.ndarray, tcp_measured: np.ndarray | None = None) -> dict:
        rng = self.np_random
        if tcp_measured is None:
            tcp_measured = self._tcp_true() + rng.normal(0.0, self.cfg.noise.pose_std_m, 3)
        obs = {"wrist_rgb": self.camera.read(self.data, rng)}
        for side, pad in self.pads.items():
            rgb, depth = pad.read(self.model, self.data, rng, self._gel_displacement)
            obs[f"tactile_{side}"] = rgb
            obs[f"tactile_{side}_depth"] = depth
        obs["wrench"] = np.asarray(wrench, dtype=np.float32)
        obs["tcp_pos"] = np.asarray(tcp_measured, dtype=np.float32)
        obs["target_pos"] = self.controller.target_m.astype(np.float32)
        self._last_obs = obs
        return obs

    def render(self):
        if self.render_mode == "rgb_array" and self._last_obs is not None:
            return self._last_obs["wrist_rgb"]
        return None

    def close(self) -> None:
        self.camera.close()
