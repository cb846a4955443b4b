"""The paper's hybrid position–force controller: axis-dependent impedance around a virtual target.

The impedance law itself (stiff in x/y, compliant in z, critically damped) runs inside MuJoCo's
integrator as servo actuators on the carriage, every physics step. This class owns the virtual
end-effector target: a policy-rate increment moves it, and between policy steps the servo setpoint
walks toward it in small steps at the controller rate, so motion stays smooth under contact.
"""

from __future__ import annotations

import numpy as np

from cdp_sim.config import ControllerConfig


class HybridController:
    def __init__(self, cfg: ControllerConfig, carriage_origin_m: np.ndarray):
        self.cfg = cfg
        self._origin = np.asarray(carriage_origin_m, dtype=float)
        self.target_m = np.zeros(3)  # virtual end-effector target, world frame
        self._from_m = np.zeros(3)

    def reset(self, tcp_m: np.ndarray) -> None:
        self.target_m = np.array(tcp_m, dtype=float)
        self._from_m = self.target_m.copy()

    def apply_increment(self, increment_m: np.ndarray, tcp_m: np.ndarray) -> np.ndarray:
        """Move the virtual target by a clipped (dx, dy, dz); returns the increment actually applied.

        The target may not lead the hand by more than ``max_target_lead_z_m`` downward, which bounds
        the force the compliant z axis can build up against an obstacle.
        """
        step = np.clip(np.asarray(increment_m, dtype=float), -self.cfg.max_increment_m, self.cfg.max_increment_m)
        new_target = self.target_m + step
        new_target[2] = max(new_target[2], tcp_m[2] - self.cfg.max_target_lead_z_m)
        applied = new_target - self.target_m
        self._from_m = self.target_m
        self.target_m = new_target
        return applied

    def setpoint(self, fraction: float) -> np.ndarray:
        """Servo command (relative to the carriage origin) ``fraction`` of the way to the new target."""
        return self._from_m + (self.target_m - self._from_m) * fraction - self._origin
