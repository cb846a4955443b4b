"""What resists a plug as it mates: the contacts' sliding friction once the pins engage, then the latch.

The latch arm rides over its catch (a detent: the force rises and falls again over ``detent_travel_m``) and
clicks in; from then on the connector is latched, which is what a real insertion's success means. Both forces
act along the insertion axis, depend only on how deep the plug's tip is, and are applied to the plug body, so
the wrist F/T feels them through the grasp as the hand feels a real housing's mating force.
"""

from __future__ import annotations

import math

from cdp_sim.config import LatchConfig


class Latch:
    def __init__(self, cfg: LatchConfig, mating_depth_m: float, pin_engagement_depth_m: float, pins: int):
        self.cfg = cfg
        self.click_depth_m = mating_depth_m - cfg.latched_above_mated_m
        self._catch_depth_m = self.click_depth_m - cfg.detent_travel_m
        self._pin_depth_m = pin_engagement_depth_m
        self._drag_n = cfg.contact_drag_n_per_pin * pins
        self.has_catch = cfg.detent_force_n > 0  # it can click in (without one, only the contacts drag)
        self.enabled = self.has_catch or self._drag_n > 0
        self.latched = False
        self._rest_depth_m: float | None = None

    def reset(self) -> None:
        self.latched = False
        self._rest_depth_m = None

    def force_up_n(self, depth_m: float) -> float:
        """The force pushing the plug back out at tip depth ``depth_m`` below the socket mouth; clicks the latch
        once the tip passes the catch."""
        force = 0.0
        if self._drag_n > 0 and depth_m > self._pin_depth_m:
            # Dry friction as the contacts' springs see it: they deflect up to contact_drag_slip_m, then slide, so
            # the force opposes the motion without a jump MuJoCo's explicit external forces would ring on.
            slip = self.cfg.contact_drag_slip_m
            rest = self._pin_depth_m if self._rest_depth_m is None else self._rest_depth_m
            rest = min(max(rest, depth_m - slip), depth_m + slip)
            self._rest_depth_m = rest
            force += self._drag_n * (depth_m - rest) / slip
        else:
            self._rest_depth_m = None
        if self.has_catch and not self.latched:
            travelled = (depth_m - self._catch_depth_m) / self.cfg.detent_travel_m
            if travelled >= 1.0:
                self.latched = True
            elif travelled > 0.0:
                force += self.cfg.detent_force_n * math.sin(math.pi * travelled)
        return force
