"""Connector specs: the geometry of a plug–socket pair as data, loaded from TOML files.

A spec describes the plug housing; the socket cavity is the same outline grown by ``clearance_mm``
per side. Shipped specs live in ``cdp_sim/connectors/``; a user adds a connector by writing another
TOML file and passing its path wherever a connector name is accepted.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from cdp_sim.errors import ConfigError
from cdp_sim.tomlconfig import dataclass_from_dict, read_toml

SIDES = ("+x", "-x", "+y", "-y")


@dataclass(frozen=True)
class PolarizationKey:
    """A rib on one side wall of the plug over its mating length, with a matching slot in the socket.

    ``offset_mm`` is the rib centre along the side (y for ±x sides, x for ±y sides) from the
    housing centre.
    """

    side: str
    offset_mm: float
    width_mm: float
    depth_mm: float

    def __post_init__(self) -> None:
        if self.side not in SIDES:
            raise ValueError(f"keys: side must be one of {', '.join(SIDES)}, got '{self.side}'")
        if self.width_mm <= 0 or self.depth_mm <= 0:
            raise ValueError("keys: width_mm and depth_mm must be positive")


@dataclass(frozen=True)
class ConnectorSpec:
    """Plug housing and mating geometry. x is along the pin rows, y across them (the gripper pads
    press the ±y faces), z is the insertion axis."""

    name: str
    display_name: str
    domain: str  # "in" (trained on) or "out" (held out for generalization)
    source: str  # where the dimensions come from, and how approximate they are
    housing_width_mm: float  # x
    housing_depth_mm: float  # y
    housing_height_mm: float  # z, whole plug
    mating_depth_mm: float  # how far the plug enters the socket when fully mated
    pin_rows: int
    pin_cols: int
    pin_pitch_mm: float
    pin_diameter_mm: float
    chamfer_mm: float  # socket entry chamfer, 45°
    clearance_mm: float = 0.05  # plug–socket gap per side
    keys: tuple[PolarizationKey, ...] = ()
    grip_ribs_mm: tuple[float, ...] = ()  # x positions of vertical ribs on the ±y faces (felt by tactile)
    housing_rgba: tuple[float, float, float, float] = (0.92, 0.91, 0.86, 1.0)
    socket_rgba: tuple[float, float, float, float] = (0.90, 0.89, 0.84, 1.0)
    pin_rgba: tuple[float, float, float, float] = (0.80, 0.65, 0.30, 1.0)

    def __post_init__(self) -> None:
        if self.domain not in ("in", "out"):
            raise ValueError(f"domain must be 'in' or 'out', got '{self.domain}'")
        for name in ("housing_width_mm", "housing_depth_mm", "housing_height_mm", "mating_depth_mm",
                     "pin_pitch_mm", "pin_diameter_mm"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.clearance_mm <= 0:
            raise ValueError(f"clearance_mm must be positive, got {self.clearance_mm}")
        if self.chamfer_mm < 0:
            raise ValueError(f"chamfer_mm must not be negative, got {self.chamfer_mm}")
        if self.pin_rows < 1 or self.pin_cols < 1:
            raise ValueError("pin_rows and pin_cols must be at least 1")
        if self.mating_depth_mm >= self.housing_height_mm - 3.0:
            raise ValueError("mating_depth_mm must leave at least 3 mm of housing above the socket to grasp")
        for name in ("housing_rgba", "socket_rgba", "pin_rgba"):
            if not all(0.0 <= c <= 1.0 for c in getattr(self, name)):
                raise ValueError(f"{name} entries must lie in [0, 1]")
        if not self.keys:
            raise ValueError("keys: at least one polarization key is required (only one orientation may mate)")
        if self.is_symmetric_under_half_turn():
            raise ValueError("keys: the key layout is symmetric under a 180° turn, so two orientations would mate")

    @property
    def pin_count(self) -> int:
        return self.pin_rows * self.pin_cols

    def is_symmetric_under_half_turn(self) -> bool:
        """True if turning the plug 180° about z maps its keys onto themselves."""
        flip = {"+x": "-x", "-x": "+x", "+y": "-y", "-y": "+y"}

        def signature(keys):
            return sorted((k.side, round(k.offset_mm, 3), round(k.width_mm, 3), round(k.depth_mm, 3)) for k in keys)

        turned = [PolarizationKey(flip[k.side], -k.offset_mm, k.width_mm, k.depth_mm) for k in self.keys]
        return signature(turned) == signature(self.keys)


def _shipped_dir():
    return resources.files("cdp_sim") / "connectors"


def shipped_connector_names() -> list[str]:
    """Names of the connectors that ship with the package, in-domain first."""
    specs = [load_connector_file(Path(str(p))) for p in _shipped_dir().iterdir() if p.name.endswith(".toml")]
    return [s.name for s in sorted(specs, key=lambda s: (s.domain != "in", s.name))]


def load_connector_file(path: Path) -> ConnectorSpec:
    data = read_toml(path)
    spec = dataclass_from_dict(ConnectorSpec, data, str(path))
    if spec.name != path.stem:
        raise ConfigError(str(path), f"field 'name' is '{spec.name}' but the file is named '{path.stem}.toml'")
    return spec


def load_connector(name_or_path: str | Path) -> ConnectorSpec:
    """A shipped connector by name, or any connector TOML file by path."""
    path = Path(name_or_path)
    if path.suffix == ".toml":
        return load_connector_file(path)
    shipped = _shipped_dir() / f"{name_or_path}.toml"
    if not shipped.is_file():
        known = ", ".join(shipped_connector_names())
        raise ConfigError(str(name_or_path), f"unknown connector (shipped: {known}; or give a .toml path)")
    return load_connector_file(Path(str(shipped)))
