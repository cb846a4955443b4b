"""Simulator settings: one frozen dataclass per concern, all SI units unless a name says otherwise.

``SimConfig`` gathers them; ``load_sim_config`` reads a TOML file whose tables mirror the fields
(``[physics]``, ``[controller]``, …), so a run's settings can be saved beside its outputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from cdp_sim.errors import ConfigError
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
    # Where a socket wall meets its key slot's piece, both pieces' tops ramp down over this length (1:10), so a plug
    # sliding along the face is not caught at the seam (cdp_sim/scene.py). 0: flush pieces (v1).
    seam_ramp_m: float = 0.0
    # Continue the mouth's 45° entry chamfer round each key slot's entry: a wall's end at its key slot drops to the
    # chamfer's depth over the chamfer's width, as on a moulded housing. false: the end is a vertical face, on which a
    # housing corner riding down the mouth's chamfer into the slot's opening catches as the plug slides along (v1).
    key_slot_lead_in: bool = False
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
    # How far the housing can slip along the pads each way before it meets an end stop (the palm above it, the
    # fingertips' end): from there on the force rises as against a wall. inf: no stop.
    grasp_slip_travel_m: float = float("inf")
    # The rotations and the normal compression a parallel grasp pins only as stiffly as its gels: roll about the
    # pad surface's horizontal axis (x), yaw about the finger axis (z), the housing shifting across the pads (y)
    # as one gel compresses and the other relaxes. inf: pinned, no joint (v1).
    grasp_roll_stiffness_nm_per_rad: float = float("inf")
    grasp_yaw_stiffness_nm_per_rad: float = float("inf")
    grasp_normal_stiffness_n_per_m: float = float("inf")

    def __post_init__(self) -> None:
        if self.dt_s <= 0 or self.solref_timeconst_s < 2 * self.dt_s:
            raise ValueError("physics: need dt_s > 0 and solref_timeconst_s >= 2 * dt_s")
        if self.seam_ramp_m < 0:
            raise ValueError("physics: seam_ramp_m must be >= 0")
        if self.grasp_tilt_stiffness_nm_per_rad <= 0 or self.grasp_shear_stiffness_n_per_m <= 0:
            raise ValueError("physics: grasp_tilt_stiffness_nm_per_rad and grasp_shear_stiffness_n_per_m must be > 0")
        if self.grasp_slip_force_n <= 0:
            raise ValueError("physics: grasp_slip_force_n must be > 0 (inf for a grasp that never slips)")
        if self.grasp_slip_travel_m <= 0:
            raise ValueError("physics: grasp_slip_travel_m must be > 0 (inf for slip without an end stop)")
        for name in ("grasp_roll_stiffness_nm_per_rad", "grasp_yaw_stiffness_nm_per_rad",
                     "grasp_normal_stiffness_n_per_m"):
            if getattr(self, name) <= 0:
                raise ValueError(f"physics: {name} must be > 0 (inf pins that motion)")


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
    # The grip force, relative to the nominal one, drawn in this range: how far the housing presses into each gel
    # (tactile.squeeze_m) and the force at which it slips over them (physics.grasp_slip_force_n) scale with it.
    grip_force_scale: tuple[float, float] = (1.0, 1.0)
    # The bench's brightness scaled by a factor drawn in this range, apart from the connector's.
    bench_brightness: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        for name in ("housing_brightness", "grip_force_scale", "bench_brightness"):
            low, high = getattr(self, name)
            if not 0 < low <= high:
                raise ValueError(f"randomization: {name} must be [low, high] with 0 < low <= high")


@dataclass(frozen=True)
class LatchConfig:
    """What resists the plug as it mates: the contacts' sliding friction once the pins engage, then the housing's
    latch arm riding over its catch (a detent) and clicking in. Off by default: v1 mates on depth alone."""

    detent_force_n: float = 0.0  # peak force of the latch arm over its catch; 0: no latch
    detent_travel_m: float = 0.0008  # from the arm meeting the catch to the click
    latched_above_mated_m: float = 0.0003  # the click: this far above full mating depth
    contact_drag_n_per_pin: float = 0.0  # each pin's sliding friction while engaged
    # The contacts' springs deflect this far before they slide, which keeps the friction force smooth for MuJoCo.
    contact_drag_slip_m: float = 0.0001

    def __post_init__(self) -> None:
        if self.detent_force_n < 0 or self.contact_drag_n_per_pin < 0:
            raise ValueError("latch: detent_force_n and contact_drag_n_per_pin must be >= 0")
        if self.detent_travel_m <= 0 or self.latched_above_mated_m < 0 or self.contact_drag_slip_m <= 0:
            raise ValueError("latch: need detent_travel_m > 0, latched_above_mated_m >= 0 and contact_drag_slip_m > 0")


SUCCESS_CRITERIA = ("depth", "latched")


@dataclass(frozen=True)
class TaskConfig:
    t_max_s: float = 12.0
    safety_xy_m: float = 0.006  # |x - x*| or |y - y*| beyond this ends the episode
    force_limit_n: float = 25.0  # |Fz| beyond this is damage
    # |(Fx, Fy)| beyond this stops the robot, as a real cell's lateral-force guard does; inf: no guard (v1).
    lateral_force_limit_n: float = float("inf")
    success_depth_margin_m: float = 0.0008  # "depth": mated when within this of full mating depth
    success: str = "depth"  # or "latched": the latch has clicked in (needs latch.detent_force_n > 0)
    start_height_m: float = 0.006  # plug tip above the socket mouth at reset
    settle_s: float = 0.1  # at reset: physics settles, then the F/T is tared

    def __post_init__(self) -> None:
        if self.success not in SUCCESS_CRITERIA:
            raise ValueError(f"task: success must be one of {', '.join(SUCCESS_CRITERIA)}, got '{self.success}'")
        if self.t_max_s <= 0 or self.lateral_force_limit_n <= 0 or self.force_limit_n <= 0:
            raise ValueError("task: t_max_s, force_limit_n and lateral_force_limit_n must be > 0")


@dataclass(frozen=True)
class SimConfig:
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    tactile: TactileConfig = field(default_factory=TactileConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    latch: LatchConfig = field(default_factory=LatchConfig)

    def __post_init__(self) -> None:
        if self.task.success == "latched" and self.latch.detent_force_n <= 0:
            raise ValueError("task: success = 'latched' needs a latch (latch.detent_force_n > 0)")

    @property
    def substeps_per_tick(self) -> int:
        """Physics steps per controller tick."""
        return round(1.0 / (self.controller.controller_rate_hz * self.physics.dt_s))

    @property
    def ticks_per_action(self) -> int:
        """Controller ticks per policy step."""
        return round(self.controller.controller_rate_hz / self.controller.policy_rate_hz)


# A settings file's table for the scripted demonstrator (``scripted:PROFILE``); the simulator's settings skip it.
DEMONSTRATOR_TABLE = "scripted"


def shipped_profile_names() -> list[str]:
    """Names of the settings files that ship with the package (``cdp_sim/profiles/NAME.toml``)."""
    return sorted(_shipped_profiles())


def _shipped_profiles() -> dict[str, Path]:
    folder = resources.files("cdp_sim") / "profiles"
    return {p.name.removesuffix(".toml"): Path(str(p)) for p in folder.iterdir() if p.name.endswith(".toml")}


def read_settings_file(name_or_path: str | Path) -> tuple[Path, dict]:
    """The path and tables of a settings file, or of a shipped profile by its name (``v2``). A path ending in
    ``.toml`` or naming an existing file is read as a file; a name is never joined to a folder."""
    path = Path(name_or_path)
    if not str(name_or_path).endswith(".toml") and not path.exists():
        shipped = _shipped_profiles()
        if str(name_or_path) not in shipped:
            raise ConfigError(str(name_or_path), f"no such settings file or shipped profile (profiles: "
                                                 f"{', '.join(sorted(shipped))}; or a path ending in .toml)")
        path = shipped[str(name_or_path)]
    return path, read_toml(path)


def load_sim_config(name_or_path: str | Path) -> SimConfig:
    path, tables = read_settings_file(name_or_path)
    tables = {name: table for name, table in tables.items() if name != DEMONSTRATOR_TABLE}
    return dataclass_from_dict(SimConfig, tables, str(path))
