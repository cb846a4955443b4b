"""The paper's scripted demonstrator: approach → alignment → insertion, switched by force thresholds.

It sees the same observation a policy does, plus the privileged aligned pose (x*, y*) and mated
height from ``info["privileged"]`` — the "known errors" the paper's data collection relies on, by
default kept current where the plug slips in hand (``follow_in_hand_slip``, a departure from the paper
that the v2 profile turns off) — and emits the same (dx, dy, dz) increments a policy would, with the
phase it is in.

With ``perturbation_std_m`` > 0 it collects DART-style demonstrations (Laskey et al., 2017): the
increment sent to the robot carries lateral Gaussian noise, while the recorded action stays the
expert's own. The demos then visit the off-path states a learned policy drifts into, each labelled
with the expert's correction from there.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np

from cdp_sim.config import DEMONSTRATOR_TABLE, ControllerConfig, read_settings_file
from cdp_sim.tomlconfig import dataclass_from_dict, dataclass_to_dict, table_digest

PHASES = ("approach", "alignment", "insertion")


@dataclass(frozen=True)
class DemonstratorConfig:
    contact_force_n: float = 0.8  # z_th^1: Fz above this ends the approach
    release_force_n: float = 0.4  # z_th^2: Fz below this (after contact) ends the alignment
    press_force_n: float = 1.0  # Fz held by the force-controlled z axis during alignment
    insertion_force_n: float = 3.0  # the most the z axis may press while advancing
    align_gain: float = 0.5  # k_P, per policy step: A = -k_P (x_r - x*) + k_F F_xy
    insertion_align_gain: float = 0.5  # k_P once past the alignment phase
    # k_F: yield to lateral contact force, in m per N per step. The stiff lateral servo cannot let a
    # plug that tilted in hand re-centre itself; this force-guided term does.
    force_guidance_m_per_n: float = 0.0002
    force_guidance_max_m: float = 0.001  # per step
    approach_speed_m_s: float = 0.01
    # The fastest the hand slides sideways while aligning, the plug pressed onto the socket face; inf: only the
    # controller's step limit.
    align_speed_m_s: float = float("inf")
    # The same cap once inserting, where the P-law and the force guidance would otherwise close a residual offset or
    # yield to the chamfer's push in one step, up to the controller's limit; inf: no cap.
    insertion_slide_speed_m_s: float = float("inf")
    # The lateral force the guidance yields to: the mean of the wrench samples over this window before each step,
    # as a compliance controller filters its F/T; 0: the newest reading, its noise in every label.
    guidance_force_window_s: float = 0.0
    insertion_speed_m_s: float = 0.01
    mated_margin_m: float = 0.0005  # z_th: insertion is done when z_r < mated height + this
    # The thresholds act on the median Fz of the wrench samples in this window before each step.
    force_filter_window_s: float = 0.006
    perturbation_std_m: float = 0.0  # lateral noise on the executed increment, per axis and step, before insertion
    # Centre the plug's actual tip over the socket rather than put the hand at the upright plug's aligned
    # pose. On a grasp soft enough for the plug to tilt in hand the two differ by that tilt, which the
    # wrench barely shows and the fingertip gels do.
    align_actual_tip: bool = False
    # Once the tip is this deep in the socket, servo the hand to the upright plug's aligned pose instead: the
    # walls now hold the tip, and centring it only keeps the plug tilted, which wedges it (a jam a policy
    # gets into and the demonstrator's own path seldom does). 0: never.
    upright_in_socket_m: float = 0.0
    # Keep x* and the mated height current where the plug slips in hand: privileged, as the paper's demonstrator
    # knows only the socket pose for the grasp it holds at the start. false: both stay as they were at reset.
    follow_in_hand_slip: bool = True
    # x* for the grasp as it holds at the start, in-hand tilt included: the hand pose a teacher records by putting
    # this plug's tip over the socket. false: the upright plug's aligned pose (v1), which leaves a tilted grasp's tip
    # beside a narrow chamfer.
    align_grasped_tip: bool = False

    def __post_init__(self) -> None:
        if self.perturbation_std_m < 0 or self.upright_in_socket_m < 0:
            raise ValueError("demonstrator: perturbation_std_m and upright_in_socket_m must be >= 0")
        if self.align_speed_m_s <= 0 or self.insertion_slide_speed_m_s <= 0:
            raise ValueError("demonstrator: align_speed_m_s and insertion_slide_speed_m_s must be > 0 (inf: no limit)")
        if self.guidance_force_window_s < 0:
            raise ValueError("demonstrator: guidance_force_window_s must be >= 0")


@dataclass
class DemonstratorStep:
    action: np.ndarray  # what is recorded: the demonstrator's own decision
    phase: str
    executed: np.ndarray | None = None  # what the robot is sent, where that differs (an injected perturbation)


class ScriptedDemonstrator:
    name = "scripted"

    def describe(self) -> dict:
        """What an episode file records about its driver."""
        cfg = dataclasses.asdict(self.cfg)
        digest = table_digest(cfg)
        thresholds = {k: cfg[k] for k in ("contact_force_n", "release_force_n", "mated_margin_m")}
        return {"driver": self.name, "config_hash": digest, "thresholds": thresholds, "config": cfg}

    def __init__(self, controller: ControllerConfig, cfg: DemonstratorConfig | None = None):
        self.cfg = cfg or DemonstratorConfig()
        self.stiffness_z = controller.stiffness_z_n_per_m
        self.max_increment_m = controller.max_increment_m
        self.dt_s = 1.0 / controller.policy_rate_hz
        self.phase = PHASES[0]
        self._aligned_xy = np.zeros(2)
        self._grasped_shift_xy = np.zeros(2)
        self._tip_error_xy = np.zeros(2)
        self._tip_depth_m = 0.0
        self._mated_z = 0.0
        self._noise = np.random.default_rng(0)

    def reset(self, obs: dict, info: dict) -> None:
        self.phase = "approach"
        self._noise = np.random.default_rng([int(info.get("seed") or 0), 7919])  # the same seed, the same episode
        self._read_privileged(info, at_reset=True)

    def _read_privileged(self, info: dict, at_reset: bool = False) -> None:
        privileged = info["privileged"]
        upright_xy = np.asarray(privileged["aligned_tcp_xy_m"], dtype=float)
        if at_reset:
            grasped_xy = np.subtract(privileged["socket_xy_m"], privileged["plug_in_gripper_m"][:2])
            self._grasped_shift_xy = grasped_xy - upright_xy if self.cfg.align_grasped_tip else np.zeros(2)
        if at_reset or self.cfg.follow_in_hand_slip:
            self._aligned_xy = upright_xy + self._grasped_shift_xy
            self._mated_z = float(privileged["mated_tcp_z_m"])
        self._tip_error_xy = np.subtract(privileged["plug_tip_m"][:2], privileged["socket_xy_m"])
        self._tip_depth_m = -float(privileged["plug_tip_m"][2])  # the socket face is at z = 0

    def _filtered_fz(self, obs: dict, info: dict) -> float:
        if "wrench_samples" not in info:  # the first step: only the reset observation
            return float(obs["wrench"][2])
        times = info["sample_times_s"]
        recent = times > times[-1] - self.cfg.force_filter_window_s
        return float(np.median(info["wrench_samples"][recent, 2]))

    def _guidance_force(self, obs: dict, info: dict) -> np.ndarray:
        if self.cfg.guidance_force_window_s <= 0 or "wrench_samples" not in info:
            return obs["wrench"][:2].astype(float)
        times = info["sample_times_s"]
        recent = times > times[-1] - self.cfg.guidance_force_window_s
        return info["wrench_samples"][recent, :2].astype(float).mean(axis=0)

    def act(self, obs: dict, info: dict) -> DemonstratorStep:
        step = self._decide(obs, info)
        # Not once inserting: inside the socket mouth the walls, not the servo, hold the plug laterally,
        # and noise there only presses it into them.
        if self.cfg.perturbation_std_m > 0 and step.phase != "insertion":
            step.executed = step.action.copy()
            step.executed[:2] += self._noise.normal(0.0, self.cfg.perturbation_std_m, 2)
        return step

    def _decide(self, obs: dict, info: dict) -> DemonstratorStep:
        c = self.cfg
        self._read_privileged(info)
        fz = self._filtered_fz(obs, info)
        tcp = obs["tcp_pos"].astype(float)
        target = obs["target_pos"].astype(float)
        if self.phase == "approach" and fz > c.contact_force_n:
            self.phase = "alignment"
        elif self.phase == "alignment" and fz < c.release_force_n:
            self.phase = "insertion"
        action = np.zeros(3)
        if self.phase == "approach":
            action[2] = -c.approach_speed_m_s * self.dt_s
            return DemonstratorStep(action, self.phase)
        lateral_force = self._guidance_force(obs, info)
        gain = c.align_gain if self.phase == "alignment" else c.insertion_align_gain
        guidance = np.clip(c.force_guidance_m_per_n * lateral_force, -c.force_guidance_max_m, c.force_guidance_max_m)
        in_socket = 0 < c.upright_in_socket_m <= self._tip_depth_m
        error = self._tip_error_xy if c.align_actual_tip and not in_socket else tcp[:2] - self._aligned_xy
        action[:2] = -gain * error + guidance
        slide_m = (c.align_speed_m_s if self.phase == "alignment" else c.insertion_slide_speed_m_s) * self.dt_s
        lateral = np.hypot(*action[:2])
        if lateral > slide_m:
            action[:2] *= slide_m / lateral
        if self.phase == "alignment":
            # Force control on z: put the compliant axis' target where its spring presses press_force_n.
            action[2] = (tcp[2] - c.press_force_n / self.stiffness_z) - target[2]
        elif tcp[2] > self._mated_z + c.mated_margin_m:
            advanced = target[2] - c.insertion_speed_m_s * self.dt_s
            action[2] = max(advanced, tcp[2] - c.insertion_force_n / self.stiffness_z) - target[2]
        # What the controller would apply: where a policy has pushed the target deep, the back-off to
        # press_force_n can be many millimetres, and a label that large only distorts a policy's action scale.
        return DemonstratorStep(np.clip(action, -self.max_increment_m, self.max_increment_m), self.phase)


def profile_demonstrator(profile: str) -> DemonstratorConfig:
    """The demonstrator's settings of a settings profile or file (its ``[scripted]`` table)."""
    path, tables = read_settings_file(profile)
    return dataclass_from_dict(DemonstratorConfig, tables.get(DEMONSTRATOR_TABLE, {}), str(path),
                               prefix=f"{DEMONSTRATOR_TABLE}.")


def make_scripted_driver(env, argument: str | None) -> ScriptedDemonstrator:
    """Driver factory registered as ``scripted`` (see ``cdp_data.drivers``). The argument, if any, is a
    settings profile or file whose ``[scripted]`` table gives the settings (``scripted:v2``), then overrides of
    ``DemonstratorConfig`` fields with JSON values: ``scripted:v2,perturbation_std_m=0.0003,align_actual_tip=true``."""
    items = list(filter(None, (argument or "").split(",")))
    settings = dataclass_to_dict(profile_demonstrator(items.pop(0))) if items and "=" not in items[0] else {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"expected FIELD=VALUE, got '{item}' (a settings profile may only come first)")
        try:
            settings[name] = json.loads(value)
        except json.JSONDecodeError:
            raise ValueError(f"'{name}' needs a JSON value (a number, true or false), got '{value}'") from None
    return ScriptedDemonstrator(env.cfg.controller,
                                dataclass_from_dict(DemonstratorConfig, settings, "scripted demonstrator"))
