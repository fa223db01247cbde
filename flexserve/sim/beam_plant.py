"""The test plant's beam: a fine FE cantilever in both planes, stepped exactly at the sensor rate.

This is deliberately *not* the estimators' model: it uses many more elements (N >= 8, default 10),
and a first-order (linear-between-samples) hold of the tip force, i.e. the exact response to a
piecewise-linear force, where the observers assume a zero-order hold. The axial force p is held per
sample; discretisations are cached per p rounded to ``p_resolution_N``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from flexserve.model import BeamModel, BeamParameters

MAX_CACHED_DISCRETISATIONS = 512  # p bins kept (each ~15 kB for N = 10)


@dataclass(frozen=True)
class BeamPlantStep:
    """Plant outputs for a block of n samples (both planes: index 0 = plane y, 1 = plane z)."""

    q: np.ndarray  # (n, 2, 2N) generalized coordinates [m, rad]
    qdot: np.ndarray  # (n, 2, 2N)
    root_reaction: np.ndarray  # (n, 2, 2) Q_m = (R_w [N], R_theta [N m]) per plane, clamp on beam
    tip_deflection_m: np.ndarray  # (n, 2) w_y(L), w_z(L)
    tip_force_N: np.ndarray  # (n, 2) the transverse tip force that was applied
    axial_force_N: np.ndarray  # (n,) p, compression positive


class BeamPlant:
    """Linear FE beam (eqs. 16–17 on N elements), exact first-order-hold discretisation at ``sample_rate_hz``."""

    def __init__(
        self,
        params: BeamParameters | None = None,
        sample_rate_hz: float = 7812.0,
        p_resolution_N: float = 0.01,
    ) -> None:
        params = params if params is not None else BeamParameters(n_elements=10)
        if params.n_elements < 8:
            raise ValueError(f"BeamPlant: n_elements = {params.n_elements}: the plant needs >= 8 elements")
        if not sample_rate_hz > 0:
            raise ValueError(f"BeamPlant: sample_rate_hz = {sample_rate_hz!r}: must be > 0")
        self.model = BeamModel(params)
        self.sample_rate_hz = float(sample_rate_hz)
        self.p_resolution_N = float(p_resolution_N)
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        n = self.model.n_dof
        self.x = np.zeros((2, 2 * n))  # (plane, (q, qdot))
        self.u = np.zeros(2)  # tip force held at the previous sample

    def reset(self) -> None:
        self.x[:] = 0.0
        self.u[:] = 0.0

    def discretisation(self, p_N: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(Phi, Gamma0, Gamma1, C, D) of the FOH step for p rounded to the cache resolution."""
        key = int(round(p_N / self.p_resolution_N))
        if key in self._cache:
            self._cache[key] = self._cache.pop(key)  # most recently used last
        else:
            if len(self._cache) >= MAX_CACHED_DISCRETISATIONS:
                del self._cache[next(iter(self._cache))]  # least recently used
            a, b, c, d = self.model.state_space(key * self.p_resolution_N)
            ns = a.shape[0]
            dt = 1.0 / self.sample_rate_hz
            augmented = np.zeros((ns + 2, ns + 2))
            augmented[:ns, :ns] = a * dt
            augmented[:ns, ns] = b[:, 0] * dt
            augmented[ns, ns + 1] = 1.0
            e = scipy.linalg.expm(augmented)
            phi, gamma0, gamma1 = e[:ns, :ns], e[:ns, ns], e[:ns, ns + 1]
            self._cache[key] = (phi, gamma0, gamma1, c, d[:, 0])
        return self._cache[key]

    def step_block(self, tip_force_N: np.ndarray, axial_force_N: np.ndarray) -> BeamPlantStep:
        """Advance one sample per row of ``tip_force_N`` (n, 2) [N] with axial force ``axial_force_N`` (n,) [N].

        The force is linear between the previous sample and each new one (first-order hold); the
        outputs are taken at each new sample time.
        """
        forces = np.atleast_2d(np.asarray(tip_force_N, dtype=float))
        p = np.broadcast_to(np.asarray(axial_force_N, dtype=float), forces.shape[:1])
        n_samples, n = forces.shape[0], self.model.n_dof
        states = np.empty((n_samples, 2, 2 * n))
        reactions = np.empty((n_samples, 2, 2))
        for i in range(n_samples):
            phi, gamma0, gamma1, c, d = self.discretisation(float(p[i]))
            du = forces[i] - self.u
            self.x = self.x @ phi.T + np.outer(self.u, gamma0) + np.outer(du, gamma1)
            self.u = forces[i].copy()
            states[i] = self.x
            reactions[i] = self.x @ c.T + np.outer(self.u, d)
        return BeamPlantStep(
            q=states[:, :, :n],
            qdot=states[:, :, n:],
            root_reaction=reactions,
            tip_deflection_m=states[:, :, n - 2],
            tip_force_N=forces,
            axial_force_N=np.array(p),
        )
