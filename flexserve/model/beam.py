"""Finite-element Euler–Bernoulli cantilever with axial (geometric) stiffness — one bending plane.

The matrices are constant for a given :class:`BeamParameters` (pinocchio's "model" side): build a
:class:`BeamModel` once, then evaluate it for any generalized coordinates q or axial force p.
Both bending planes of the nozzle share these matrices (docs/model.md E11).

Conventions (docs/model.md §1):
* x runs along the undeformed tool from the root (x = 0, clamped at the holder) to the tip (x = L).
* Nodal DOFs (w_i, theta_i = w'(x_i)) on N equal elements of length l = L/N with cubic Hermite shape
  functions. ``q`` holds the 2N free DOFs (the clamp w_0 = theta_0 = 0 removed); tip DOFs are q[-2:].
* ``p`` is the axial tip force, **compression positive** (the surface pushes the tip towards the
  flange). With the paper's own eqs. (1)-(6) this gives K(p) = K_ben - p K_geo (erratum E1: the printed
  "+p" is the tension form; with it the nozzle stiffens when pressed and never buckles).
* Q_m = (R_w, R_theta) is the generalized reaction the clamp exerts on the beam (eq. 17, E3), not the
  sensor reading; :mod:`flexserve.model.mount` maps sensor wrenches to it.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import scipy.linalg

from flexserve.model.params import BeamParameters


def hermite_shape(xi: np.ndarray, l: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cubic Hermite shape functions φ (eq. 9) and their x-derivatives on one element.

    ``xi`` ∈ [0, 1] is the local coordinate s/l. Returns (φ, φ', φ''), each of shape xi.shape + (4,),
    ordered as the element DOFs (w_a, theta_a, w_b, theta_b).
    """
    xi = np.asarray(xi, dtype=float)
    x2, x3 = xi**2, xi**3
    phi = np.stack([1 - 3 * x2 + 2 * x3, l * (xi - 2 * x2 + x3), 3 * x2 - 2 * x3, l * (x3 - x2)], axis=-1)
    dphi = np.stack([(-6 * xi + 6 * x2) / l, 1 - 4 * xi + 3 * x2, (6 * xi - 6 * x2) / l, 3 * x2 - 2 * xi], axis=-1)
    ddphi = np.stack([(-6 + 12 * xi) / l**2, (-4 + 6 * xi) / l, (6 - 12 * xi) / l**2, (6 * xi - 2) / l], axis=-1)
    return phi, dphi, ddphi


def element_mass_basis(l: float) -> np.ndarray:
    """∫φφᵀ dx over one element (Appendix I): M = rhoA·this, C = alpha_M·this (eqs. 10, 11)."""
    return (l / 420.0) * np.array(
        [
            [156, 22 * l, 54, -13 * l],
            [22 * l, 4 * l**2, 13 * l, -3 * l**2],
            [54, 13 * l, 156, -22 * l],
            [-13 * l, -3 * l**2, -22 * l, 4 * l**2],
        ]
    )


def element_bending_basis(l: float) -> np.ndarray:
    """∫φ''φ''ᵀ dx over one element (Appendix I): K_ben = EI·this (eq. 12)."""
    return (1.0 / l**3) * np.array(
        [
            [12, 6 * l, -12, 6 * l],
            [6 * l, 4 * l**2, -6 * l, 2 * l**2],
            [-12, -6 * l, 12, -6 * l],
            [6 * l, 2 * l**2, -6 * l, 4 * l**2],
        ]
    )


def element_geometric_basis(l: float) -> np.ndarray:
    """∫φ'φ'ᵀ dx over one element (Appendix I with p = 1): K_geo(p) = p·this (eq. 13)."""
    return (1.0 / (30.0 * l)) * np.array(
        [
            [36, 3 * l, -36, 3 * l],
            [3 * l, 4 * l**2, -3 * l, -(l**2)],
            [-36, -3 * l, 36, -3 * l],
            [3 * l, -(l**2), -3 * l, 4 * l**2],
        ]
    )


def assemble(element: np.ndarray, n_elements: int) -> np.ndarray:
    """Assemble identical 4×4 element matrices on the 2(N+1) nodal DOFs, root node first."""
    size = 2 * (n_elements + 1)
    full = np.zeros((size, size))
    for e in range(n_elements):
        full[2 * e : 2 * e + 4, 2 * e : 2 * e + 4] += element
    return full


class BeamModel:
    """Constant FE matrices of one bending plane, split into free (q) and clamped (root) DOFs.

    Attributes ``M``, ``C``, ``K_ben``, ``K_geo`` are the free-free blocks (2N × 2N); ``root_mass``,
    ``root_damping``, ``root_bending`` and ``root_geometric`` are the rows of the clamped DOFs against the
    free ones (2 × 2N), i.e. M_m, C_m, K_m of eq. (17). ``K_geo`` (p = 1) is also U_L of eq. (26).
    """

    def __init__(self, params: BeamParameters | None = None) -> None:
        self.params = params if params is not None else BeamParameters()
        n = self.params.n_elements
        self.element_length_m = self.params.length_m / n
        l = self.element_length_m
        mass_basis = assemble(element_mass_basis(l), n)
        full = {
            "M": self.params.mass_per_length_kg_m * mass_basis,
            "C": self.params.alpha_m_Ns_m2 * mass_basis,
            "K_ben": self.params.bending_stiffness_Nm2 * assemble(element_bending_basis(l), n),
            "K_geo": assemble(element_geometric_basis(l), n),
        }
        free, root = slice(2, None), slice(0, 2)
        self.M = full["M"][free, free]
        self.C = full["C"][free, free]
        self.K_ben = full["K_ben"][free, free]
        self.K_geo = full["K_geo"][free, free]
        self.root_mass = full["M"][root, free]
        self.root_damping = full["C"][root, free]
        self.root_bending = full["K_ben"][root, free]
        self.root_geometric = full["K_geo"][root, free]
        self.n_dof = 2 * n
        self.tip_input = np.zeros(self.n_dof)
        self.tip_input[-2] = 1.0
        for matrix in (self.M, self.C, self.K_ben, self.K_geo, self.tip_input):
            matrix.flags.writeable = False

    @property
    def length_m(self) -> float:
        return self.params.length_m

    # --- stiffness as a function of the axial force -------------------------------------------------
    def stiffness(self, p_N: float) -> np.ndarray:
        """K(p) = K_ben - p K_geo (eq. 14 with the sign of erratum E1; p compression positive)."""
        return self.K_ben - p_N * self.K_geo

    def root_stiffness(self, p_N: float) -> np.ndarray:
        """K_m(p) = K_ben,m - p K_geo,m: clamped-DOF rows of the stiffness (eq. 17)."""
        return self.root_bending - p_N * self.root_geometric

    # --- statics and modes --------------------------------------------------------------------------
    def static_deflection(self, force_N: float, p_N: float = 0.0) -> np.ndarray:
        """q under a static transverse tip force ``force_N`` and axial force ``p_N``."""
        return np.linalg.solve(self.stiffness(p_N), self.tip_input * force_N)

    def tip_compliance(self, p_N: float = 0.0) -> float:
        """c(p) = w(L)/F for a static tip load [m/N]; F·L³/(3EI) at p = 0."""
        return float(self.static_deflection(1.0, p_N)[-2])

    def root_reaction_static(self, q: np.ndarray, p_N: float = 0.0) -> np.ndarray:
        """Clamp-on-beam reaction (R_w, R_theta) of a static state q: K_m(p) q."""
        return self.root_stiffness(p_N) @ q

    def eigenfrequencies_hz(self, p_N: float = 0.0) -> np.ndarray:
        """Undamped natural frequencies, ascending [Hz]."""
        eigenvalues = scipy.linalg.eigh(self.stiffness(p_N), self.M, eigvals_only=True)
        return np.sqrt(np.clip(eigenvalues, 0.0, None)) / (2.0 * np.pi)

    def buckling_load_N(self) -> float:
        """Smallest compressive p that makes K(p) singular (Euler: pi² EI / (4 L²) from above)."""
        return float(scipy.linalg.eigh(self.K_ben, self.K_geo, eigvals_only=True)[0])

    # --- dynamics: eqs. (16) and (17) ---------------------------------------------------------------
    @cached_property
    def _mass_inverse(self) -> np.ndarray:
        return np.linalg.inv(self.M)

    def state_space(self, p_N: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C, D) with x = (q, q̇), input = transverse tip force [N], output Q_m = (R_w, R_theta).

        Eq. (16): ẋ = A x + B F. Eq. (17): Q_m = (K_m - M_m M⁻¹K) q + (C_m - M_m M⁻¹C) q̇ + M_m M⁻¹ e F
        (C_m does not depend on p: erratum E3). D = M_m M⁻¹ e is a consistent-mass artefact that
        vanishes as N grows (docs/model.md §4); the UIO's rank condition depends on it.
        """
        n = self.n_dof
        minv = self._mass_inverse
        k = self.stiffness(p_N)
        a = np.block([[np.zeros((n, n)), np.eye(n)], [-minv @ k, -minv @ self.C]])
        b = np.concatenate([np.zeros(n), minv @ self.tip_input])[:, None]
        mm_minv = self.root_mass @ minv
        c = np.hstack([self.root_stiffness(p_N) - mm_minv @ k, self.root_damping - mm_minv @ self.C])
        d = (mm_minv @ self.tip_input)[:, None]
        return a, b, c, d

    # --- shape: eq. (9) -----------------------------------------------------------------------------
    def _element_coordinates(self, x_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.clip(np.asarray(x_m, dtype=float), 0.0, self.length_m)
        index = np.minimum((x / self.element_length_m).astype(int), self.params.n_elements - 1)
        return index, x / self.element_length_m - index

    def _element_dofs(self, q: np.ndarray, index: np.ndarray) -> np.ndarray:
        nodal = np.concatenate([np.zeros(q.shape[:-1] + (2,)), q], axis=-1)
        gather = 2 * index[..., None] + np.arange(4)
        return np.take(nodal, gather, axis=-1)

    def deflection(self, q: np.ndarray, x_m: np.ndarray) -> np.ndarray:
        """w(x) = φᵀ(x) q at stations ``x_m`` (any shape) for one state q (2N,) [m]."""
        index, xi = self._element_coordinates(x_m)
        phi, _, _ = hermite_shape(xi, self.element_length_m)
        return np.sum(phi * self._element_dofs(np.asarray(q, float), index), axis=-1)

    def slope(self, q: np.ndarray, x_m: np.ndarray) -> np.ndarray:
        """w'(x) at stations ``x_m`` for one state q [rad]."""
        index, xi = self._element_coordinates(x_m)
        _, dphi, _ = hermite_shape(xi, self.element_length_m)
        return np.sum(dphi * self._element_dofs(np.asarray(q, float), index), axis=-1)

    # --- tip kinematics: eqs. (22), (25), (26) --------------------------------------------------------
    def foreshortening(self, q_y: np.ndarray, q_z: np.ndarray) -> np.ndarray:
        """u(L) = ½ (q_yᵀ U_L q_y + q_zᵀ U_L q_z) with U_L = K_geo (eq. 26, errata E2/E11) [m].

        Accepts single states (2N,) or blocks (n, 2N).
        """
        u = self.K_geo
        return 0.5 * (np.einsum("...i,ij,...j->...", q_y, u, q_y) + np.einsum("...i,ij,...j->...", q_z, u, q_z))

    def tip_position(self, q_y: np.ndarray, q_z: np.ndarray) -> np.ndarray:
        """e_r = (L - u(L), w_y(L), w_z(L)) in the nozzle frame (eq. 22/25) [m]; (…, 3)."""
        q_y, q_z = np.asarray(q_y, float), np.asarray(q_z, float)
        return _columns(self.length_m - self.foreshortening(q_y, q_z), q_y[..., -2], q_z[..., -2])

    def tip_velocity(self, q_y: np.ndarray, q_z: np.ndarray, qd_y: np.ndarray, qd_z: np.ndarray) -> np.ndarray:
        """ė_r = (-(q_yᵀ U_L q̇_y + q_zᵀ U_L q̇_z), ẇ_y(L), ẇ_z(L)) in the nozzle frame (eq. 25) [m/s]."""
        u = self.K_geo
        axial = np.einsum("...i,ij,...j->...", q_y, u, qd_y) + np.einsum("...i,ij,...j->...", q_z, u, qd_z)
        return _columns(-axial, np.asarray(qd_y)[..., -2], np.asarray(qd_z)[..., -2])


def _columns(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(…, 3) from three (…) arrays: ``np.stack(..., axis=-1)`` without its per-call overhead."""
    out = np.empty((*np.shape(x), 3))
    out[..., 0], out[..., 1], out[..., 2] = x, y, z
    return out
