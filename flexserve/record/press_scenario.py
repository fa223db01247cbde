"""A scripted calibration experiment for the plant: a slow sideways press on a ledge, then a release.

The tool is held horizontal (tool axis along world +x), its tip above a rigid horizontal floor that
ends at a ledge (x = ``ledge_x_m``). Phases of the *rigid* (undeflected) tip:

1. rest ``rest_s`` at ``gap_m`` above the floor (tare and baseline);
2. press: lowered by ``gap_m + depth_m`` over ``press_s`` (smoothstep, slow against the nozzle's
   first period), so the floor bends the nozzle sideways by ~``depth_m``;
3. hold ``hold_s``;
4. slide forward along the tool axis at ``slide_speed_m_s`` until the tip passes the ledge and
   the load vanishes within one sample: a step release, the nozzle rings at its first mode;
5. hold still (``ring_s``) while the ringing decays.

The floor is transverse to the tool, so the press measures the tip's bending stiffness 3EI/L^3
(an axial press, ``rotvec`` = tool down, would only measure the surface: the model's nozzle is
axially rigid).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from flexserve.model import BeamParameters, ToolMount
from flexserve.sim.scenarios import TcpMotion, rigid_tip_offset_tcp_m

#: TCP orientation with the tool axis (TCP z) along world +x: a quarter turn about world y.
TOOL_ALONG_X_ROTVEC = (0.0, np.pi / 2, 0.0)


@dataclass(frozen=True)
class Ledge:
    """Horizontal floor at ``height_m`` for x < ``edge_x_m``, nothing beyond (a drop of 1 m)."""

    edge_x_m: float
    height_m: float = 0.0

    def height(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        x = np.asarray(x_m, dtype=float)
        return np.where(x < self.edge_x_m, self.height_m, self.height_m - 1.0) + 0.0 * np.asarray(y_m, dtype=float)

    def normal(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        shape = np.broadcast(np.asarray(x_m), np.asarray(y_m)).shape
        return np.broadcast_to(np.array([0.0, 0.0, 1.0]), shape + (3,)).copy()


def _smoothstep(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tau = np.clip(tau, 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(np.pi * tau)), 0.5 * np.pi * np.sin(np.pi * tau)


@dataclass(frozen=True)
class PressRelease:
    """The calibration experiment (module docstring); times [s], lengths [m], base frame."""

    name: str = "press-release"
    ledge_x_m: float = 0.5
    tip_back_from_ledge_m: float = 0.004
    gap_m: float = 0.0005
    depth_m: float = 0.001
    rest_s: float = 0.8
    press_s: float = 2.0
    hold_s: float = 0.3
    slide_speed_m_s: float = 0.02
    overshoot_m: float = 0.002
    ring_s: float = 1.0
    rotvec: tuple[float, float, float] = TOOL_ALONG_X_ROTVEC
    mount: ToolMount = field(default_factory=ToolMount, repr=False)
    beam: BeamParameters = field(default_factory=lambda: BeamParameters(n_elements=10), repr=False)

    @property
    def surface(self) -> Ledge:
        return Ledge(self.ledge_x_m)

    @property
    def slide_s(self) -> float:
        return (self.tip_back_from_ledge_m + self.overshoot_m) / self.slide_speed_m_s

    @property
    def duration_s(self) -> float:
        return self.rest_s + self.press_s + self.hold_s + self.slide_s + self.ring_s

    @property
    def release_time_s(self) -> float:
        """When the rigid tip passes the ledge (the deflected tip a little later or earlier)."""
        return self.rest_s + self.press_s + self.hold_s + self.tip_back_from_ledge_m / self.slide_speed_m_s

    def _rigid_tip(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        drop = self.gap_m + self.depth_m
        sigma, dsigma = _smoothstep((t - self.rest_s) / self.press_s)
        z = self.gap_m - drop * sigma
        vz = -drop * dsigma / self.press_s
        slide_start = self.rest_s + self.press_s + self.hold_s
        travel = np.clip((t - slide_start) * self.slide_speed_m_s, 0.0, self.tip_back_from_ledge_m + self.overshoot_m)
        sliding = (t > slide_start) & (t < slide_start + self.slide_s)
        x = self.ledge_x_m - self.tip_back_from_ledge_m + travel
        vx = np.where(sliding, self.slide_speed_m_s, 0.0)
        zero = np.zeros_like(t)
        return np.stack([x, zero, z], axis=-1), np.stack([vx, zero, vz], axis=-1)

    def motion(self, time_s: np.ndarray) -> TcpMotion:
        t = np.atleast_1d(np.asarray(time_s, dtype=float))
        tip, velocity = self._rigid_tip(t)
        offset = Rotation.from_rotvec(self.rotvec).apply(rigid_tip_offset_tcp_m(self.mount, self.beam))
        rotvec = np.broadcast_to(np.asarray(self.rotvec, dtype=float), tip.shape).copy()
        return TcpMotion(tip - offset, rotvec, velocity, np.zeros_like(velocity))

    def tip_force_nozzle_N(self, time_s: np.ndarray) -> None:
        return None
