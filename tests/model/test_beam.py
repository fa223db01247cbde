"""The FE beam against textbook results for several element counts."""

import math

import numpy as np
import pytest
from scipy.integrate import quad

from flexserve.model import BeamModel, BeamParameters, hermite_shape
from flexserve.model.beam import element_bending_basis, element_geometric_basis, element_mass_basis

pytestmark = pytest.mark.unit

PARAMS = BeamParameters()
L, EI = PARAMS.length_m, PARAMS.bending_stiffness_Nm2
ELEMENT_COUNTS = [1, 2, 5, 10]


def model(n: int, **overrides) -> BeamModel:
    return BeamModel(BeamParameters(n_elements=n, **overrides))


@pytest.mark.parametrize("basis, derivative", [(element_mass_basis, 0), (element_geometric_basis, 1), (element_bending_basis, 2)])
def test_appendix_matrices_equal_quadrature_of_shape_functions(basis, derivative):
    """Appendix I matrices = ∫ φ^(k) φ^(k)ᵀ dx (eqs. 10–13), by Gauss quadrature of the shape functions."""
    l = 0.004
    numeric = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            integrand = lambda s: hermite_shape(s / l, l)[derivative][i] * hermite_shape(s / l, l)[derivative][j]
            numeric[i, j] = quad(integrand, 0.0, l)[0]
    np.testing.assert_allclose(basis(l), numeric, rtol=1e-10, atol=1e-14 * np.abs(numeric).max())


def test_shape_functions_interpolate_nodal_values():
    phi, dphi, _ = hermite_shape(np.array([0.0, 1.0]), 0.01)
    np.testing.assert_allclose(phi[0], [1, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(phi[1], [0, 0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(dphi[0], [0, 1, 0, 0], atol=1e-13)
    np.testing.assert_allclose(dphi[1], [0, 0, 0, 1], atol=1e-13)


@pytest.mark.parametrize("n", ELEMENT_COUNTS)
def test_static_tip_deflection_and_slope(n):
    """w(L) = F L³/(3EI), w'(L) = F L²/(2EI), and w(x) = F x²(3L - x)/(6EI) inside the elements."""
    m, force = model(n), 0.7
    q = m.static_deflection(force)
    assert q[-2] == pytest.approx(force * L**3 / (3 * EI), rel=1e-10)
    assert q[-1] == pytest.approx(force * L**2 / (2 * EI), rel=1e-10)
    assert m.tip_compliance() == pytest.approx(L**3 / (3 * EI), rel=1e-10)
    x = np.linspace(0, L, 37)
    np.testing.assert_allclose(m.deflection(q, x), force * x**2 * (3 * L - x) / (6 * EI), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(m.slope(q, x), force * x * (2 * L - x) / (2 * EI), rtol=1e-9, atol=1e-13)


@pytest.mark.parametrize("n", ELEMENT_COUNTS)
def test_root_reaction_of_tip_load(n):
    """The clamp holds a tip load F with (-F, -F L); with axial force p it adds the P-delta moment."""
    m, force = model(n), 1.0
    np.testing.assert_allclose(m.root_reaction_static(m.static_deflection(force)), [-force, -force * L], rtol=1e-10)
    p = 5.0
    q = m.static_deflection(force, p)
    r_w, r_theta = m.root_reaction_static(q, p)
    assert r_w == pytest.approx(-force, rel=1e-9)
    assert r_theta == pytest.approx(-(force * L + p * q[-2]), rel=1e-9)


def test_compression_softens_like_the_exact_beam_column():
    """Under compression P = 0.3 P_cr the tip compliance is (tan kL - kL)/(P k) (docs/model.md E1)."""
    p = 0.3 * PARAMS.euler_buckling_load_N
    k = math.sqrt(p / EI)
    exact = (math.tan(k * L) - k * L) / (p * k)
    assert exact == pytest.approx(0.76222e-3, rel=1e-4)
    assert model(10).tip_compliance(p) == pytest.approx(exact, rel=1e-6)
    assert model(10).tip_compliance(-p) < model(10).tip_compliance(0.0)  # tension stiffens


@pytest.mark.parametrize("n, tolerance", [(1, 6e-3), (2, 6e-4), (5, 2e-5), (10, 2e-6)])
def test_buckling_load_converges_to_euler_from_above(n, tolerance):
    ratio = model(n).buckling_load_N() / PARAMS.euler_buckling_load_N
    assert 1.0 < ratio < 1.0 + 1.3 * tolerance


def test_buckling_error_decreases_with_elements():
    errors = [model(n).buckling_load_N() / PARAMS.euler_buckling_load_N - 1 for n in ELEMENT_COUNTS]
    assert all(a > b > 0 for a, b in zip(errors, errors[1:]))


def test_eigenfrequencies_converge_to_cantilever_values():
    """omega_n = (beta_n L)² sqrt(EI/(rhoA L⁴)) with beta_n L = 1.8751, 4.6941, 7.8548."""
    rho_a = PARAMS.mass_per_length_kg_m
    exact = np.array([1.87510407, 4.69409113, 7.85475744]) ** 2 * math.sqrt(EI / (rho_a * L**4)) / (2 * math.pi)
    assert exact[0] == pytest.approx(72.8, abs=0.05)
    errors = [np.abs(model(n).eigenfrequencies_hz()[:3] / exact - 1) for n in [5, 10, 20]]
    for coarse, fine in zip(errors, errors[1:]):
        assert np.all(coarse / fine > 12)  # Hermite elements: eigenvalue error O(h^4)
    assert errors[-1].max() < 2e-5
    assert model(1).eigenfrequencies_hz()[0] / exact[0] - 1 == pytest.approx(4.8e-3, rel=0.05)


def test_axial_compression_lowers_first_frequency():
    """At p = 0.3 P_cr the first frequency falls to about 0.846 f1(0) (docs/model.md §3)."""
    m = model(10)
    ratio = m.eigenfrequencies_hz(0.3 * PARAMS.euler_buckling_load_N)[0] / m.eigenfrequencies_hz()[0]
    assert ratio == pytest.approx(0.846, abs=0.003)


@pytest.mark.parametrize("n", ELEMENT_COUNTS)
def test_foreshortening_of_tip_load(n):
    """u(L) = ½∫w'² = 3 w(L)²/(5 L) for a static tip load, exact with Hermite elements; both planes add."""
    m = model(n)
    q = m.static_deflection(1.0)
    zero = np.zeros_like(q)
    w_tip = q[-2]
    assert m.foreshortening(q, zero) == pytest.approx(3 * w_tip**2 / (5 * L), rel=1e-10)
    assert m.foreshortening(q, zero) == pytest.approx(11.4796e-6, rel=1e-4)
    assert m.foreshortening(q, q) == pytest.approx(2 * 3 * w_tip**2 / (5 * L), rel=1e-10)
    x = np.linspace(0, L, 20001)
    direct = 0.5 * np.trapezoid(m.slope(q, x) ** 2, x)
    assert m.foreshortening(q, zero) == pytest.approx(direct, rel=1e-6)


def test_tip_position_and_velocity():
    m = model(4)
    rng = np.random.default_rng(1)
    q_y, q_z = m.static_deflection(0.4), m.static_deflection(-0.9)
    e_r = m.tip_position(q_y, q_z)
    np.testing.assert_allclose(e_r, [L - m.foreshortening(q_y, q_z), q_y[-2], q_z[-2]])
    qd_y, qd_z = rng.standard_normal(m.n_dof) * 1e-3, rng.standard_normal(m.n_dof) * 1e-3
    h = 1e-6
    numeric = (m.tip_position(q_y + h * qd_y, q_z + h * qd_z) - m.tip_position(q_y - h * qd_y, q_z - h * qd_z)) / (2 * h)
    np.testing.assert_allclose(m.tip_velocity(q_y, q_z, qd_y, qd_z), numeric, rtol=1e-6, atol=1e-12)
    block = m.tip_position(np.stack([q_y, q_z]), np.stack([q_z, q_y]))
    assert block.shape == (2, 3)


@pytest.mark.parametrize("n", [1, 3, 10])
def test_measurement_equation_matches_direct_clamp_rows(n):
    """Eq. (17) output C x + D F equals M_m q̈ + C_m q̇ + K_m q with q̈ from eq. (16)."""
    m = model(n)
    p = 3.0
    a, b, c, d = m.state_space(p)
    rng = np.random.default_rng(n)
    x, force = rng.standard_normal(2 * m.n_dof) * 1e-4, 0.8
    xdot = a @ x + b[:, 0] * force
    q, qd, qdd = x[: m.n_dof], x[m.n_dof :], xdot[m.n_dof :]
    direct = m.root_mass @ qdd + m.root_damping @ qd + m.root_stiffness(p) @ q
    np.testing.assert_allclose(c @ x + d[:, 0] * force, direct, rtol=1e-9, atol=1e-12)


def test_feedthrough_is_a_consistent_mass_artefact_that_vanishes():
    """D = M_m M⁻¹ e is (-0.5, -0.1 L) for N = 1 and decays with N (docs/model.md §4)."""
    np.testing.assert_allclose(model(1).state_space()[3][:, 0], [-0.5, -0.1 * L], rtol=1e-9)
    magnitudes = [abs(model(n).state_space()[3][0, 0]) for n in [1, 2, 5, 10]]
    assert all(a > b for a, b in zip(magnitudes, magnitudes[1:]))
    assert magnitudes[-1] < 1e-5


def test_rigid_body_checks_of_full_matrices():
    """Mass of a unit translation is rhoA L; bending stiffness annihilates rigid-body motion."""
    from flexserve.model.beam import assemble

    n, l = 3, L / 3
    mass = PARAMS.mass_per_length_kg_m * assemble(element_mass_basis(l), n)
    stiffness = assemble(element_bending_basis(l), n)
    translation = np.tile([1.0, 0.0], n + 1)
    x_nodes = np.linspace(0, L, n + 1)
    rotation = np.column_stack([x_nodes, np.ones(n + 1)]).ravel()
    assert translation @ mass @ translation == pytest.approx(PARAMS.mass_per_length_kg_m * L, rel=1e-12)
    np.testing.assert_allclose(stiffness @ translation, 0, atol=1e-6)
    np.testing.assert_allclose(stiffness @ rotation, 0, atol=1e-6)


def test_damping_gives_requested_first_mode_ratio():
    """Mass-proportional damping: zeta_1 = alpha_M / (2 rhoA omega_1) (alpha_M ≈ 112 N s/m² here)."""
    p = BeamParameters(n_elements=10, damping_zeta1=0.05)
    assert p.alpha_m_Ns_m2 == pytest.approx(112, rel=0.01)
    a, *_ = BeamModel(p).state_space()
    eigenvalues = np.linalg.eigvals(a)
    slowest = eigenvalues[np.argmin(np.abs(eigenvalues))]
    assert -slowest.real / abs(slowest) == pytest.approx(0.05, rel=1e-3)
