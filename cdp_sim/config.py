"""Simulator settings: one frozen dataclass per concern, all SI units unless a name says otherwise.

``SimConfig`` gathers them; ``load_sim_config`` reads a TOML file whose tables mirror the fields
(``[physics]``, ``[controller]``, …), so a run's settings can be saved beside its outputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from cdp_sim.tomlconfig import dataclass_from_dict, read_toml

# High-level (dx, dy, dz) increments per second: the policy's step rate, also the rate of a dataset's rows.
POLICY_RATE_HZ = 10.0


@dataclass(frozen=True)
class PhysicsConfig:
    # Contacts penetrate about (impact speed x solref time constant), and the time constant must stay
    # >= 2 * dt_s for MuJoCo to honour it: 0.5 ms / 1 ms keeps a 10 mm/s touch-down and wall contacts
    # under 0.2 x a 40 µm clearance (measured: 5.0-6.1 µm on all six connectors).
    dt_s: float = 0.0005
    solref_timeconst_s: float = 0.001
    solref_dampratio: float = 1.0
    # A narrow impedance transition (width in metres) makes contacts stiff within tens of µm of
    # penetration; MuJoCo's default (1 mm) would let the plug sink through a 50 µm clearance.
    solimp: tuple[float, float, float] = (0.95, 0.99, 0.0005)
    impratio: float = 10.0
    friction: float = 0.3  # plug–socket sliding friction (nylon on nylon)
    # The grasp is two 2 mm gels (shear modulus ~0.1 MPa) over ~1 cm² of contact each, so in hand it is
    # compliant. Shear along the pad surface (x and z): G·A/t for both pads, ~1e4 N/m; inf holds the plug
    # rigidly there. Twist about the pad normal: G·J/t estimates ~0.1 N·m/rad; at 0.5 the scripted
    # demonstrator inserts 178 of 180 episodes (30 per connector), at 0.2 with rigid shear 22 of 30 TE 4-pos.
    grasp_tilt_stiffness_nm_per_rad: float = 0.5
    grasp_shear_stiffness_n_per_m: float = 1e4
    # Beyond the gels' elastic shear the housing slides over them once the in-hand force along the pads
    # exceeds the grasp's friction (μ x grip force, both pads), and stays where it slid: an in-hand pose
    # change that the wrench no longer shows once the force is gone. inf: the plug never slips.
    grasp_slip_force_n: float = float("inf")

    def __post_init__(self) -> None:
        if self.dt_s <= 0 or self.solref_timeconst_s < 2 * self.dt_s:
            raise ValueError("physics: need dt_s > 0 and solref_timeconst_s >= 2 * dt_s")
        if self.grasp_tilt_stiffness_nm_per_rad <= 0 or self.grasp_shear_stiffness_n_per_m <= 0:
            raise ValueError("physics: grasp_tilt_stiffness_nm_per_rad and grasp_shear_stiffness_n_per_m must be > 0")
        if self.grasp_slip_force_n <= 0:
            raise ValueError("physics: grasp_slip_force_n must be > 0 (inf for a grasp that never slips)")


@dataclass(frozen=True)
class ControllerConfig:
    """Axis-dependent impedance around a virtual end-effector target (the paper's hybrid controller)."""

    stiffness_xy_n_per_m: float = 20000.0  # stiff: position control for lateral alignment
    stiffness_z_n_per_m: float = 300.0  # compliant: pressing the target 1 cm below gives 3 N
    damping_ratio: float = 1.0
    controller_rate_hz: float = 500.0  # target interpolation and wrench sampling
    policy_rate_hz: float = POLICY_RATE_HZ
    max_increment_m: float = 0.002  # per policy step and axis
    max_target_lead_z_m: float = 0.03  # the target may not run further than this below the hand
    carriage_mass_kg: float = 1.0

    def __post_init__(self) -> None:
        if self.controller_rate_hz < 500.0:
            raise ValueError("controller: controller_rate_hz must be at least 500")
        if self.policy_rate_hz <= 0 or self.controller_rate_hz % self.policy_rate_hz:
            raise ValueError("controller: controller_rate_hz must be a multiple of policy_rate_hz")


@dataclass(frozen=True)
class CameraConfig:
    width_px: int = 96
    height_px: int = 96
    fovy_deg: float = 50.0
    # (x, y, width, height) in pixels of the rendered image; None keeps the whole image.
    crop_px: tuple[int, int, int, int] | None = None


@dataclass(frozen=True)
class TactileConfig:
    width_px: int = 48
    height_px: int = 48
    pad_size_m: float = 0.016  # square sensing area of each gel pad
    gel_thickness_m: float = 0.002
    squeeze_m: float = 0.0003  # how far the grasped housing presses into each gel
    light_elevation_deg: float = 35.0
    # Dark markers printed on the gel (GelSight Mini's marker gel) at this pitch; they move with the gel's
    # shear, so in-hand slip and twist show in o(t) - o(0). 0 = a gel without markers.
    marker_pitch_m: float = 0.0012
    marker_radius_m: float = 0.0003


@dataclass(frozen=True)
class NoiseConfig:
    ft_cutoff_hz: float = 100.0  # the F/T's internal low-pass
    # White noise per reading. The paper's sensor (Mitsubishi 1F-FS001-W200) is rated 200 N and the paper gives
    # no noise figure; 0.3 N (0.15 % of the rating) is our estimate for a strain-gauge F/T of that range on a
    # moving arm. At 0.05 N (study v5) the wrench told the policy everything the gels do, and tactile was
    # redundant. Measured on TE 4-pos (100 DART demos, 40 epochs, 80 episodes) at 0.3 N: V+F 0.825, V+F+T 0.938,
    # V+F+T with its tactile change zeroed 0.875.
    force_std_n: float = 0.3
    torque_std_nm: float = 0.012
    force_bias_n: float = 0.5  # each axis' bias is drawn in ±this, then tared at episode start
    torque_bias_nm: float = 0.02
    camera_std: float = 2.0  # per-pixel, in 0–255 intensity units
    tactile_std: float = 1.5
    pose_std_m: float = 0.00001


@dataclass(frozen=True)
class RandomizationConfig:
    socket_offset_xy_m: float = 0.003  # socket centre in ±this around nominal, per axis
    grasp_offset_across_m: float = 0.0015  # plug along the pad surface (x)
    grasp_offset_along_m: float = 0.002  # plug along the finger (z: how far it sticks out)
    grasp_tilt_deg: float = 1.0  # in-hand rotation about the pad normal
    light_jitter: float = 0.15  # relative change of light intensity
    colour_jitter: float = 0.04  # absolute change of housing and table RGB
    # Housing and socket brightness scaled by a factor drawn in this range (1 = the connector's own colour).
    # Measured on TE 6-pos (100 DART demos, ContactDP 30 epochs, 50 episodes each): [0.1, 1] left zero-shot
    # TE black where it was (7 against 6 successes) and cost in-domain success (8 against 37).
    housing_brightness: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        low, high = self.housing_brightness
        if not 0 < low <= high:
            raise ValueError("randomization: housing_brightness must be [low, high] with 0 < low <= high")


@dataclass(frozen=True)
class TaskConfig:
    t_max_s: float = 12.0
    safety_xy_m: float = 0.006  # |x - x*| or |y - y*| beyond this ends the episode
    force_limit_n: float = 25.0  # |Fz| beyond this is damage
    success_depth_margin_m: float = 0.0008  # mated when within this of full mating depth
    start_height_m: float = 0.006  # plug tip above the socket mouth at reset
    settle_s: float = 0.1  # at reset: physics settles, then the F/T is tared


@dataclass(frozen=True)
class SimConfig:
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    tactile: TactileConfig = field(default_factory=TactileConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    task: TaskConfig = field(default_factory=TaskConfig)

    @property
    def substeps_per_tick(self) -> int:
        """Physics steps per controller tick."""
        return round(1.0 / (self.controller.controller_rate_hz * self.physics.dt_s))

    @property
    def ticks_per_action(self) -> int:
        """Controller ticks per policy step."""
        return round(self.controller.controller_rate_hz / self.controller.policy_rate_hz)


def load_sim_config(path: str | Path) -> SimConfig:
    return dataclass_from_dict(SimConfig, read_toml(path), str(path))
