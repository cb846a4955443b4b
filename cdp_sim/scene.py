"""Connector spec → MJCF scene: table, socket, and the plug held in a parallel gripper.

Frames: z = 0 is the socket mouth, z up. The tool centre point (TCP) is the origin of the
``gripper`` body, midway between the two tactile pads; a three-slide carriage (the robot) moves it.
The ``ft`` site sits where the gripper meets the carriage (the robot flange). The plug hangs in the
gripper on a hinge about the pad normal (y), the one rotation a parallel grasp does not pin, and on
two slides along the pads (x, z) for the gels' shear, so contact tilts and shifts it in hand —
visible to the tactile pads (and their markers) and the wrist F/T. Where configured (v2), slides for
slip over the gels, hinges for roll (x) and yaw (z) and a slide across the pads (y) join them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdp_sim.config import SimConfig
from cdp_sim.connectors import GRIP_RIB_WIDTH_MM, ConnectorSpec

MM = 1e-3

# Geom groups: 0 socket/table, 1 plug (the only geoms the tactile rays hit), 2 gripper, 3 gel pads.
PLUG_GROUP = 1
# Contact bitmasks: only plug ↔ socket pairs collide.
SOCKET_BITS = 'contype="1" conaffinity="2"'
PLUG_BITS = 'contype="2" conaffinity="1"'
VISUAL_BITS = 'contype="0" conaffinity="0"'

FLOOR_GAP_M = 0.5 * MM  # socket floor sits this far below full mating depth
SEAM_RAMP_SLOPE = 0.1  # a key-slot seam's ramp drops this much per metre of its length
PIN_LENGTH_OF_MATING = 0.6  # the socket's pins stand this fraction of the mating depth
PLUG_MASS_KG = 0.005
GRIPPER_MASS_KG = 0.3
CARRIER_MASS_KG = 1e-4  # the slipping housing's frame, where the plug needs more than six dofs in hand
TILT_DAMPING_NMS_PER_RAD = 0.02
# Raises the tilt joint's effective inertia so a stiff (2 Nm/rad) grasp on a 5 g plug stays stable at dt = 1 ms.
TILT_ARMATURE_KG_M2 = 5e-5
# Likewise the gel-shear slides: a bare 5 g plug on 1e4 N/m is pushed ~20 µm into the socket walls by contact
# impulses at dt = 0.5 ms; with 60 g of armature <= 6 µm (measured), and it still settles in ~10 ms (62 Hz).
SHEAR_ARMATURE_KG = 0.06
SHEAR_DAMPING_RATIO = 1.0
# The in-hand slip slides are dry friction. MuJoCo's default soft friction lets a stuck plug creep ~0.7 mm/s
# under 1 N; this stiff reference holds it to ~1 µm over an episode (measured, TE 4-pos, 6 N limit).
SLIP_SOLREF = "0.001 1"
SLIP_SOLIMP = "0.9999 0.9999 0.001"
PAD_AXES = (("x", "1 0 0"), ("z", "0 0 1"))  # the in-hand slides' axes, along the pad surface


@dataclass(frozen=True)
class SceneLayout:
    """Where things are, in metres, for the env and sensors (all derived from the spec)."""

    pad_size_m: float
    pad_offset_y_m: float  # |y| of each gel's contact surface in the gripper frame
    tip_in_gripper_m: tuple[float, float, float]  # plug tip (bottom centre) at zero grasp offset
    start_tcp_z_m: float  # TCP height at reset, nominal grasp
    mating_depth_m: float
    pin_engagement_depth_m: float  # tip depth below the socket mouth at which the plug meets the pins


def scene_layout(spec: ConnectorSpec, cfg: SimConfig) -> SceneLayout:
    pad = cfg.tactile.pad_size_m
    # The pad's lower edge sits 2.5 mm above the mated depth, so fingers clear the socket when mated
    # even with the plug 2 mm deeper in the grasp.
    tip_z = -(spec.mating_depth_mm * MM + 2.5 * MM + pad / 2)
    return SceneLayout(
        pad_size_m=pad,
        pad_offset_y_m=spec.housing_depth_mm * MM / 2 - cfg.tactile.squeeze_m,
        tip_in_gripper_m=(0.0, 0.0, tip_z),
        start_tcp_z_m=cfg.task.start_height_m - tip_z,
        mating_depth_m=spec.mating_depth_mm * MM,
        pin_engagement_depth_m=(1 - PIN_LENGTH_OF_MATING) * spec.mating_depth_mm * MM + FLOOR_GAP_M,
    )


def _f(*values: float) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _box(name: str, centre, half, rgba, bits: str, group: int, cls: str = "") -> str:
    cls_attr = f' class="{cls}"' if cls else ""
    return (f'<geom name="{name}" type="box" pos="{_f(*centre)}" size="{_f(*half)}" '
            f'rgba="{_f(*rgba)}" {bits} group="{group}"{cls_attr}/>')


def _wall_intervals(lo: float, hi: float, gaps: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """[lo, hi] minus the gap intervals."""
    pieces, start = [], lo
    for g0, g1 in sorted(gaps):
        if g0 > start:
            pieces.append((start, g0))
        start = max(start, g1)
    if hi > start:
        pieces.append((start, hi))
    return pieces


class _SocketBuilder:
    """Walls with key slots and a 45° entry chamfer, a floor, a base and (visual) pins."""

    def __init__(self, spec: ConnectorSpec, seam_ramp_m: float = 0.0, key_slot_lead_in: bool = False):
        self.spec = spec
        self.seam_ramp_m = seam_ramp_m
        self.key_slot_lead_in = key_slot_lead_in
        self.meshes: list[str] = []
        self.geoms: list[str] = []
        self.c = spec.clearance_mm * MM
        self.ch = spec.chamfer_mm * MM
        self.depth = spec.mating_depth_mm * MM + FLOOR_GAP_M
        self.t = spec.socket_wall_mm * MM
        self.half_x = spec.housing_width_mm * MM / 2 + self.c  # cavity half extents
        self.half_y = spec.housing_depth_mm * MM / 2 + self.c

    def build(self) -> tuple[list[str], list[str]]:
        for side in ("+x", "-x", "+y", "-y"):
            self._side(side)
        s = self.spec
        outer_x, outer_y = self.half_x + self.t, self.half_y + self.t
        self.geoms.append(_box("socket_floor", (0, 0, -self.depth - 1.5 * MM), (outer_x, outer_y, 1.5 * MM),
                               s.socket_rgba, SOCKET_BITS, 0, "socket"))
        base_half = (outer_x + 2 * MM, outer_y + 2 * MM, 2 * MM)
        self.geoms.append(_box("socket_base", (0, 0, -self.depth - 5 * MM), base_half, s.socket_rgba, VISUAL_BITS, 0))
        pin_len = PIN_LENGTH_OF_MATING * s.mating_depth_mm * MM
        for r in range(s.pin_rows):
            for col in range(s.pin_cols):
                px = (col - (s.pin_cols - 1) / 2) * s.pin_pitch_mm * MM
                py = (r - (s.pin_rows - 1) / 2) * s.pin_pitch_mm * MM
                self.geoms.append(
                    f'<geom name="pin_{r}_{col}" type="cylinder" pos="{_f(px, py, -self.depth + pin_len / 2)}" '
                    f'size="{_f(s.pin_diameter_mm * MM / 4, pin_len / 2)}" rgba="{_f(*s.pin_rgba)}" '
                    f'{VISUAL_BITS} group="0"/>')
        return self.meshes, self.geoms

    def _side(self, side: str) -> None:
        """One wall. In the wall's own frame u runs along it, n points out of the cavity."""
        s, c, t, ch = self.spec, self.c, self.t, self.ch
        along_x = side[1] == "y"
        sign = 1.0 if side[0] == "+" else -1.0
        inner = self.half_y if along_x else self.half_x
        # ±x walls run the full outer length and own the corners; ±y walls fit between them.
        half_len = self.half_x if along_x else self.half_y + t
        gaps = []
        for k in s.keys:
            if k.side != side:
                continue
            g0, g1 = k.offset_mm * MM - k.width_mm * MM / 2 - c, k.offset_mm * MM + k.width_mm * MM / 2 + c
            gaps.append((g0, g1))
            back_n0 = inner + k.depth_mm * MM + c
            self._wall_piece(f"slot_{side}_{len(gaps)}", along_x, sign, (g0, g1), back_n0, inner + t, 0.0, False,
                             (True, True))
        edges = {g for gap in gaps for g in gap}
        for i, (u0, u1) in enumerate(_wall_intervals(-half_len, half_len, gaps)):
            self._wall_piece(f"wall_{side}_{i}", along_x, sign, (u0, u1), inner, inner + t, ch, True,
                             (u0 in edges, u1 in edges))

    def _wall_piece(self, name, along_x, sign, u_range, n0, n1, chamfer, inner_face_chamfered,
                    at_key_slot=(False, False)) -> None:
        """A wall block spanning u in u_range and n in [n0, n1], from the floor to the mouth, whose
        inner top edge is bevelled by ``chamfer`` (as a convex prism on top of a box). Ends that meet a key
        slot's piece get a shallow ramp down (``seam_ramp_m`` long), where the pieces are one moulding, or, on a
        chamfered wall with ``key_slot_lead_in``, the chamfer's lead-in."""
        u0, u1 = u_range
        s = self.spec

        def world(u, n, z):
            return (u, sign * n, z) if along_x else (sign * n, u, z)

        chamfer = chamfer if inner_face_chamfered else 0.0
        seam = self.seam_ramp_m if any(at_key_slot) else 0.0
        lead_in = self.key_slot_lead_in and chamfer > 0 and any(at_key_slot)
        if seam > 0 or lead_in:
            self._sloped_wall_piece(name, along_x, world, u_range, (n0, n1), chamfer, at_key_slot, seam, lead_in)
            return
        self._block(name, along_x, world, u_range, (n0, n1), -chamfer)
        if chamfer <= 0:
            return
        # Trapezoid cross-section (n, z): inner edge bevelled from (n0, -ch) up to (n0 + ch, 0).
        section = [(n0, -chamfer), (n1, -chamfer), (n1, 0.0), (n0 + chamfer, 0.0)]
        verts = [world(u, n, z) for u in (u0, u1) for n, z in section]
        self.meshes.append(f'<mesh name="{name}_bevel" vertex="{_f(*np.ravel(verts))}"/>')
        self.geoms.append(f'<geom name="{name}_bevel" type="mesh" mesh="{name}_bevel" rgba="{_f(*s.socket_rgba)}" '
                          f'{SOCKET_BITS} group="0" class="socket"/>')

    def _block(self, name, along_x, world, u_range, n_range, top) -> None:
        """The box of a wall piece, from the floor up to ``top``."""
        (u0, u1), (n0, n1) = u_range, n_range
        cu, cn, cz = (u0 + u1) / 2, (n0 + n1) / 2, (top - self.depth) / 2
        hu, hn, hz = (u1 - u0) / 2, (n1 - n0) / 2, (top + self.depth) / 2
        half = (hu, hn, hz) if along_x else (hn, hu, hz)
        self.geoms.append(_box(name, world(cu, cn, cz), half, self.spec.socket_rgba, SOCKET_BITS, 0, "socket"))

    def _sloped_wall_piece(self, name, along_x, world, u_range, n_range, chamfer, at_key_slot, seam, lead_in) -> None:
        """A wall piece as ``_wall_piece`` builds it whose top slopes down at its key-slot ends. A seam's ramp: two
        pieces meeting flush at the face leave the face of the next one exposed to a plug sliding across the seam by
        its contact depth (MuJoCo's soft contacts let it sink ~0.3 µm), a snag a one-piece moulding does not have. A
        lead-in: only the chamfer's strip, the part of the wall's end the slot's opening exposes, drops to the
        chamfer's depth; the rest keeps the seam's ramp, flush with the slot's piece."""
        n0, n1 = n_range
        seam_drop = SEAM_RAMP_SLOPE * seam
        seam_stations = _top_stations(u_range, at_key_slot, seam, seam_drop)
        if not lead_in:
            cap = max(chamfer, 2 * seam_drop)
            self._block(name, along_x, world, u_range, n_range, -cap)
            self._top_prism(f"{name}_top", world, (n0, n1), chamfer, cap, seam_stations)
            return
        cap = 2 * chamfer
        self._block(name, along_x, world, u_range, n_range, -cap)
        self._top_prism(f"{name}_top", world, (n0 + chamfer, n1), 0.0, cap, seam_stations)
        self._top_prism(f"{name}_lead_in", world, (n0, n0 + chamfer), chamfer, cap,
                        _top_stations(u_range, at_key_slot, chamfer, chamfer))

    def _top_prism(self, name, world, n_range, bevel, cap, stations) -> None:
        """A wall's top from ``-cap`` up to each station's (u, top), its inner edge bevelled by ``bevel``."""
        n0, n1 = n_range

        def section(top: float) -> list[tuple[float, float]]:  # (n, z)
            points = [(n0, -cap), (n1, -cap), (n1, top), (n0 + max(bevel + top, 0.0), top), (n0, min(top, -bevel))]
            return list(dict.fromkeys(points))

        verts = [world(u, n, z) for u, top in stations for n, z in section(top)]
        self.meshes.append(f'<mesh name="{name}" vertex="{_f(*np.ravel(verts))}"/>')
        self.geoms.append(f'<geom name="{name}" type="mesh" mesh="{name}" rgba="{_f(*self.spec.socket_rgba)}" '
                          f'{SOCKET_BITS} group="0" class="socket"/>')


def _top_stations(u_range, sloped_ends, length, drop) -> list[tuple[float, float]]:
    """(u, top) along a wall piece: flush at 0, down by ``drop`` over the last ``length`` at the sloped ends."""
    u0, u1 = u_range
    sloped = [end and length > 0 for end in sloped_ends]
    stations = [(u0, -drop if sloped[0] else 0.0)]
    stations += [(u0 + length, 0.0)] if sloped[0] else []
    stations += [(u1 - length, 0.0)] if sloped[1] else []
    return stations + [(u1, -drop if sloped[1] else 0.0)]


def _plug_geoms(spec: ConnectorSpec) -> list[str]:
    """Plug geoms in the plug frame (origin at the tip's bottom centre)."""
    W, D, H = spec.housing_width_mm * MM, spec.housing_depth_mm * MM, spec.housing_height_mm * MM
    md, rgba = spec.mating_depth_mm * MM, spec.housing_rgba
    geoms = [_box("plug_housing", (0, 0, H / 2), (W / 2, D / 2, H / 2), rgba, PLUG_BITS, PLUG_GROUP, "plug")]
    # Keys start above the chamfer so the housing is guided into the cavity before a key meets its slot.
    key_z0 = spec.key_bottom_mm * MM
    for i, k in enumerate(spec.keys):
        kw, kd, off = k.width_mm * MM, k.depth_mm * MM, k.offset_mm * MM
        hz, cz = (md - key_z0) / 2, (md + key_z0) / 2
        sign = 1.0 if k.side[0] == "+" else -1.0
        if k.side[1] == "x":
            centre, half = (sign * (W / 2 + kd / 2), off, cz), (kd / 2, kw / 2, hz)
        else:
            centre, half = (off, sign * (D / 2 + kd / 2), cz), (kw / 2, kd / 2, hz)
        geoms.append(_box(f"plug_key_{i}", centre, half, rgba, PLUG_BITS, PLUG_GROUP, "plug"))
    # Grip ribs: 0.25 mm proud, on both pad faces above the mating length.
    rib_z0, rib_half_w = md + 1.5 * MM, GRIP_RIB_WIDTH_MM / 2 * MM
    for i, x in enumerate(spec.grip_ribs_mm):
        for side, sign in (("l", 1.0), ("r", -1.0)):
            geoms.append(_box(f"plug_rib_{side}{i}", (x * MM, sign * (D / 2 + 0.125 * MM), (rib_z0 + H) / 2),
                              (rib_half_w, 0.125 * MM, (H - rib_z0) / 2), rgba, VISUAL_BITS, PLUG_GROUP))
    return geoms


def _shear_joints(cfg: SimConfig) -> str:
    """Slides along the pad surface (x, z): the gels' elastic shear (none for a rigid grasp)."""
    k = cfg.physics.grasp_shear_stiffness_n_per_m
    if not np.isfinite(k):
        return ""
    damping = 2 * SHEAR_DAMPING_RATIO * np.sqrt(k * (PLUG_MASS_KG + SHEAR_ARMATURE_KG))
    return "".join(f'<joint name="plug_shear_{axis}" type="slide" axis="{vec}" stiffness="{k:.6g}" '
                   f'damping="{damping:.6g}" armature="{SHEAR_ARMATURE_KG}"/>' for axis, vec in PAD_AXES)


def _slip_joints(cfg: SimConfig) -> str:
    """Slides along the pad surface in series with the shear: the housing slipping over the gels (dry friction,
    only where the grasp can slip)."""
    slip, travel = cfg.physics.grasp_slip_force_n, cfg.physics.grasp_slip_travel_m
    if not np.isfinite(slip):
        return ""
    # The stop as stiff as the contacts: on MuJoCo's default limit time constant (20 ms) a 24 N press runs the
    # slip ~5 mm past it.
    stop = (f'limited="true" range="{-travel:.6g} {travel:.6g}" '
            f'solreflimit="{cfg.physics.solref_timeconst_s:.6g} 1" ' if np.isfinite(travel) else "")
    return "".join(f'<joint name="plug_slip_{axis}" type="slide" axis="{vec}" frictionloss="{slip:.6g}" '
                   f'armature="{SHEAR_ARMATURE_KG}" {stop}'
                   f'solreffriction="{SLIP_SOLREF}" solimpfriction="{SLIP_SOLIMP}"/>' for axis, vec in PAD_AXES)


def _gel_compliance_joints(cfg: SimConfig, tcp_in_plug_z_m: float) -> str:
    """Roll (about x, through the TCP), yaw (about the plug's axis) and the shift across the pads (y) that
    the gels allow where they are configured finitely stiff; none in v1, where the grasp pins them."""
    p = cfg.physics
    joints = []
    if np.isfinite(p.grasp_normal_stiffness_n_per_m):
        k = p.grasp_normal_stiffness_n_per_m
        damping = 2 * SHEAR_DAMPING_RATIO * np.sqrt(k * (PLUG_MASS_KG + SHEAR_ARMATURE_KG))
        joints.append(f'<joint name="plug_compress_y" type="slide" axis="0 1 0" stiffness="{k:.6g}" '
                      f'damping="{damping:.6g}" armature="{SHEAR_ARMATURE_KG}"/>')
    for name, axis, pos_z, k in (("roll", "1 0 0", tcp_in_plug_z_m, p.grasp_roll_stiffness_nm_per_rad),
                                 ("yaw", "0 0 1", 0.0, p.grasp_yaw_stiffness_nm_per_rad)):
        if np.isfinite(k):
            joints.append(f'<joint name="plug_{name}" type="hinge" axis="{axis}" pos="0 0 {pos_z:.6g}" '
                          f'stiffness="{k:.6g}" damping="{TILT_DAMPING_NMS_PER_RAD}" '
                          f'armature="{TILT_ARMATURE_KG_M2}"/>')
    return "".join(joints)


def _look_at_xyaxes(pos: np.ndarray, target: np.ndarray) -> tuple[float, ...]:
    forward = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return (*right, *up)


def _gripper_xml(spec: ConnectorSpec, cfg: SimConfig, layout: SceneLayout) -> str:
    W, D, H = spec.housing_width_mm * MM, spec.housing_depth_mm * MM, spec.housing_height_mm * MM
    pad, gel = layout.pad_size_m, cfg.tactile.gel_thickness_m
    tip = np.array(layout.tip_in_gripper_m)
    finger_t = 3 * MM
    y_gel = layout.pad_offset_y_m
    palm_z = tip[2] + H + 4 * MM
    finger_top = palm_z
    finger_bottom = -pad / 2
    grey, black = (0.35, 0.36, 0.38, 1.0), (0.12, 0.12, 0.13, 1.0)
    palm_half = (max(W / 2 + 6 * MM, 15 * MM), D / 2 + gel + finger_t + 2 * MM, 5 * MM)
    parts = [_box("palm", (0, 0, palm_z + 5 * MM), palm_half, grey, VISUAL_BITS, 2)]
    for name, sign in (("left", 1.0), ("right", -1.0)):
        y_finger = sign * (y_gel + gel + finger_t / 2)
        parts.append(_box(f"finger_{name}", (0, y_finger, (finger_top + finger_bottom) / 2),
                          (pad / 2 + 1 * MM, finger_t / 2, (finger_top - finger_bottom) / 2), grey, VISUAL_BITS, 2))
        parts.append(_box(f"gel_{name}", (0, sign * (y_gel + gel / 2), 0), (pad / 2, gel / 2, pad / 2),
                          (0.55, 0.55, 0.58, 0.9), VISUAL_BITS, 3))
        # Site frame of each pad: origin at the gel surface centre, +y pointing into the gel.
        quat = "1 0 0 0" if sign > 0 else "0 0 0 1"
        parts.append(f'<site name="pad_{name}" pos="{_f(0, sign * y_gel, 0)}" quat="{quat}" size="0.001" group="3"/>')
    # Behind and above the plug, looking down past its tip: the socket mouth is in view until the
    # plug itself covers it.
    cam_pos = np.array([-(W / 2 + 16 * MM), -20 * MM, tip[2] + 16 * MM])
    cam_target = np.array([1 * MM, 0.0, tip[2] - 3 * MM])
    parts.append(f'<camera name="wrist" pos="{_f(*cam_pos)}" xyaxes="{_f(*_look_at_xyaxes(cam_pos, cam_target))}" '
                 f'fovy="{cfg.camera.fovy_deg:.6g}"/>')
    parts.append(_box("camera_body", cam_pos + np.array([-4 * MM, -2 * MM, 4 * MM]), (4 * MM, 6 * MM, 3 * MM), black,
                      VISUAL_BITS, 2))
    plug_xml = "\n          ".join(_plug_geoms(spec))
    compliance, slip = _gel_compliance_joints(cfg, -tip[2]), _slip_joints(cfg)
    # MuJoCo allows six dofs per body: with all of them, the slip slides move a carrier body the plug hangs in.
    carried = bool(compliance and slip)
    joints = _shear_joints(cfg) + ("" if carried else slip)
    plug = f"""<body name="plug" pos="{_f(*tip)}" gravcomp="1">
          {joints}
          <joint name="plug_tilt" type="hinge" axis="0 1 0" pos="0 0 {-tip[2]:.6g}"
                 stiffness="{cfg.physics.grasp_tilt_stiffness_nm_per_rad:.6g}" damping="{TILT_DAMPING_NMS_PER_RAD}"
                 armature="{TILT_ARMATURE_KG_M2}"/>{compliance}
          <inertial pos="0 0 {H / 2:.6g}" mass="{PLUG_MASS_KG}" diaginertia="2e-7 2e-7 2e-7"/>
          {plug_xml}
        </body>"""
    if carried:
        plug = f"""<body name="plug_carrier" pos="0 0 0" gravcomp="1">
          {slip}
          <inertial pos="0 0 0" mass="{CARRIER_MASS_KG}" diaginertia="1e-9 1e-9 1e-9"/>
          {plug}
        </body>"""
    return f"""
      <body name="gripper" pos="0 0 0" gravcomp="1">
        <inertial pos="0 0 {palm_z:.6g}" mass="{GRIPPER_MASS_KG}" diaginertia="2e-4 2e-4 2e-4"/>
        <site name="ft" pos="0 0 {palm_z + 10 * MM:.6g}" size="0.002" group="2"/>
        {chr(10).join('        ' + p for p in parts)}
        {plug}
      </body>"""


def build_scene_xml(spec: ConnectorSpec, cfg: SimConfig) -> str:
    """The MJCF text of the insertion scene for ``spec``."""
    p, ctl = cfg.physics, cfg.controller
    layout = scene_layout(spec, cfg)
    meshes, socket_geoms = _SocketBuilder(spec, p.seam_ramp_m, p.key_slot_lead_in).build()
    mass = ctl.carriage_mass_kg + GRIPPER_MASS_KG + PLUG_MASS_KG

    def servo(joint: str, kp: float) -> str:
        kv = 2.0 * ctl.damping_ratio * np.sqrt(kp * mass)
        return (f'<general name="servo_{joint}" joint="{joint}" gainprm="{kp:.6g}" '
                f'biastype="affine" biasprm="0 {-kp:.6g} {-kv:.6g}" ctrlrange="-0.1 0.1"/>')

    mesh_xml = "\n    ".join(meshes)
    socket_xml = "\n      ".join(socket_geoms)
    return f"""<mujoco model="cdp_{spec.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{p.dt_s:.6g}" integrator="implicitfast" cone="elliptic" impratio="{p.impratio:.6g}"
          solver="Newton" iterations="50" tolerance="1e-10"/>
  <statistic extent="0.1" center="0 0 0"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <map znear="0.005" zfar="20"/>
    <global offwidth="{max(cfg.camera.width_px, 64)}" offheight="{max(cfg.camera.height_px, 64)}"/>
    <headlight ambient="0.2 0.2 0.2" diffuse="0.35 0.35 0.35"/>
  </visual>
  <default>
    <default class="socket">
      <geom solref="{p.solref_timeconst_s:.6g} {p.solref_dampratio:.6g}" solimp="{_f(*p.solimp)}"
            friction="{p.friction:.6g} 0.005 0.0001" condim="4"/>
    </default>
    <default class="plug">
      <geom solref="{p.solref_timeconst_s:.6g} {p.solref_dampratio:.6g}" solimp="{_f(*p.solimp)}"
            friction="{p.friction:.6g} 0.005 0.0001" condim="4"/>
    </default>
  </default>
  <asset>
    <texture name="bench" type="2d" builtin="checker" width="256" height="256" rgb1="0.30 0.32 0.35"
             rgb2="0.26 0.28 0.31"/>
    <material name="bench" texture="bench" texrepeat="8 8"/>
    {mesh_xml}
  </asset>
  <worldbody>
    <light name="key" pos="0.05 -0.1 0.3" dir="-0.15 0.3 -1" diffuse="0.45 0.45 0.45" castshadow="false"/>
    <light name="fill" pos="-0.1 0.1 0.25" dir="0.3 -0.3 -1" diffuse="0.3 0.3 0.32" castshadow="false"/>
    <geom name="bench" type="box" pos="0 0 {-layout.mating_depth_m - FLOOR_GAP_M - 7.5 * MM:.6g}"
          size="0.15 0.15 0.0005" material="bench" {SOCKET_BITS} group="0" class="socket"/>
    <body name="socket" pos="0 0 0">
      {socket_xml}
    </body>
    <body name="carriage" pos="0 0 {layout.start_tcp_z_m:.6g}" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="z" type="slide" axis="0 0 1"/>
      <inertial pos="0 0 0.03" mass="{ctl.carriage_mass_kg:.6g}" diaginertia="1e-3 1e-3 1e-3"/>
{_gripper_xml(spec, cfg, layout)}
    </body>
  </worldbody>
  <actuator>
    {servo("x", ctl.stiffness_xy_n_per_m)}
    {servo("y", ctl.stiffness_xy_n_per_m)}
    {servo("z", ctl.stiffness_z_n_per_m)}
  </actuator>
  <sensor>
    <force name="ft_force" site="ft"/>
    <torque name="ft_torque" site="ft"/>
  </sensor>
</mujoco>
"""
