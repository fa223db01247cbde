"""Physical parameters of the flexible nozzle, validated once at construction.

Defaults are the paper's (Sec. III-C): L = 15 mm, E·I = 0.0021 N·m², A = 3.063e-4 m², rho = 8000 kg/m³.
The printed area is not credible for a 1.2 mm plastic tube (it is a 19.7 mm solid rod, 36.8 g of
steel; docs/model.md E10 — 3.063e-7 m² was probably meant), and E·I implies E ≈ 26 GPa for such a tube:
both are *effective* values. Identify your own tool's E·I (static push) and first natural frequency
(tap test) rather than trusting them. They are kept as defaults so that the paper's figures reproduce.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class BeamParameters:
    """Euler–Bernoulli cantilever: geometry, stiffness, mass, damping and discretisation.

    Damping is mass-proportional (eq. 7/11): C = alpha_M ∫φφᵀ = (alpha_M / rhoA) M, so the modal damping
    ratio is zeta_n = alpha_M / (2 rhoA omega_n). Give either ``damping_zeta1`` (the first mode's ratio,
    from which alpha_M is derived at zero axial force) or ``damping_alpha_m_Ns_m2`` directly, not both.
    """

    length_m: float = 0.015
    bending_stiffness_Nm2: float = 0.0021  # E·I
    density_kg_m3: float = 8.0e3
    area_m2: float = 3.063e-4  # paper's value, see module docstring
    damping_zeta1: float | None = 0.05
    damping_alpha_m_Ns_m2: float | None = None
    n_elements: int = 1

    def __post_init__(self) -> None:
        for name in ("length_m", "bending_stiffness_Nm2", "density_kg_m3", "area_m2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"BeamParameters.{name} = {value!r}: must be a finite number > 0")
        if not isinstance(self.n_elements, int) or isinstance(self.n_elements, bool) or not 1 <= self.n_elements <= 200:
            raise ValueError(f"BeamParameters.n_elements = {self.n_elements!r}: must be an integer in [1, 200]")
        if (self.damping_zeta1 is None) == (self.damping_alpha_m_Ns_m2 is None):
            raise ValueError(
                "BeamParameters: give exactly one of damping_zeta1 and damping_alpha_m_Ns_m2 "
                f"(got {self.damping_zeta1!r} and {self.damping_alpha_m_Ns_m2!r})"
            )
        if self.damping_zeta1 is not None and not (math.isfinite(self.damping_zeta1) and 0 <= self.damping_zeta1 < 1):
            raise ValueError(f"BeamParameters.damping_zeta1 = {self.damping_zeta1!r}: must be in [0, 1)")
        if self.damping_alpha_m_Ns_m2 is not None and not (
            math.isfinite(self.damping_alpha_m_Ns_m2) and self.damping_alpha_m_Ns_m2 >= 0
        ):
            raise ValueError(f"BeamParameters.damping_alpha_m_Ns_m2 = {self.damping_alpha_m_Ns_m2!r}: must be >= 0")

    @property
    def mass_per_length_kg_m(self) -> float:
        """rho·A [kg/m]."""
        return self.density_kg_m3 * self.area_m2

    @property
    def first_frequency_continuous_rad_s(self) -> float:
        """omega_1 of the continuous cantilever, (1.87510)² sqrt(EI / (rhoA L⁴)) [rad/s]."""
        beta1_l = 1.8751040687119611
        return beta1_l**2 * math.sqrt(self.bending_stiffness_Nm2 / (self.mass_per_length_kg_m * self.length_m**4))

    @property
    def alpha_m_Ns_m2(self) -> float:
        """Motion-based damping coefficient alpha_M of eq. (7) [N·s/m²]."""
        if self.damping_alpha_m_Ns_m2 is not None:
            return self.damping_alpha_m_Ns_m2
        assert self.damping_zeta1 is not None
        return 2.0 * self.damping_zeta1 * self.mass_per_length_kg_m * self.first_frequency_continuous_rad_s

    @property
    def euler_buckling_load_N(self) -> float:
        """Critical compressive tip load of the clamped-free column, pi² EI / (4 L²) [N]."""
        return math.pi**2 * self.bending_stiffness_Nm2 / (4.0 * self.length_m**2)
