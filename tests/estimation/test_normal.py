"""Surface-normal estimator (eq. 30-32): invariants, convergence on a tilted plane with Coulomb
friction, the failure without the force term, the fixed point, freezing, reset, and a membrane path."""

from __future__ import annotations

import numpy as np
import pytest

from flexserve.estimation.normal import NormalEstimator, NormalEstimatorConfig
from flexserve.estimation.surfaces import MembraneConfig, MembraneSurface, PlaneSurface, angle_between_deg

pytestmark = pytest.mark.unit

RATE_HZ = 500.0
DT = 1.0 / RATE_HZ
MU = 0.3  # Coulomb friction coefficient
NORMAL_FORCE_N = 2.0
PLANE = PlaneSurface.tilted(20.0, level_direction=(1.0, 0.0, 0.0))
VERTICAL = np.array([0.0, 0.0, 1.0])


def coulomb_contact_force(normal: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """Force of the surface on a tip sliding with ``velocity``: f_N n - mu f_N v/|v| (eq. 28)."""
    direction = velocity / np.linalg.norm(velocity, axis=-1, keepdims=True)
    return NORMAL_FORCE_N * normal - MU * NORMAL_FORCE_N * direction


def straight_slide(direction_deg: float, duration_s: float, speed_mps: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Sliding straight on the 20 deg plane at ``direction_deg`` from its level line (x axis)."""
    level = np.array([1.0, 0.0, 0.0])
    uphill = np.cross(PLANE.unit_normal, level)
    angle = np.deg2rad(direction_deg)
    velocity = speed_mps * (np.cos(angle) * level + np.sin(angle) * uphill)
    n = int(round(duration_s * RATE_HZ))
    velocity = np.tile(velocity, (n, 1))
    return velocity, coulomb_contact_force(PLANE.unit_normal, velocity)


def time_to_within(errors_deg: np.ndarray, bound_deg: float) -> float:
    """First time after which the error stays below ``bound_deg`` [s]."""
    above = np.flatnonzero(errors_deg >= bound_deg)
    return (above[-1] + 1) * DT if above.size else 0.0


def run(config: NormalEstimatorConfig, velocity: np.ndarray, force: np.ndarray, initial=VERTICAL) -> np.ndarray:
    estimator = NormalEstimator(config, initial_normal=initial)
    return estimator.update(velocity, force, np.ones(len(velocity), bool), DT)


def test_norm_is_invariant_over_1e5_steps() -> None:
    rng = np.random.default_rng(7)
    n = 100_000
    velocity = rng.normal(0.0, 0.02, (n, 3))
    force = rng.normal(0.0, 2.0, (n, 3))
    normals = run(NormalEstimatorConfig(), velocity, force)
    assert np.max(np.abs(np.linalg.norm(normals, axis=1) - 1.0)) < 1e-12


@pytest.mark.parametrize("direction_deg", [0.0, 45.0])
def test_converges_on_tilted_plane_within_a_third_of_a_second(direction_deg: float) -> None:
    velocity, force = straight_slide(direction_deg, 3.0)
    errors = angle_between_deg(run(NormalEstimatorConfig(), velocity, force), PLANE.unit_normal)
    assert errors[0] > 15.0  # starts 20 deg off (one adapted step already taken)
    assert time_to_within(errors, 2.0) < 0.3  # issue 13's target on tilted planes
    assert errors[-1] < 1e-3  # exact convergence, no bias


@pytest.mark.parametrize("direction_deg", [0.0, 45.0])
def test_paper_weighting_converges_with_large_gains(direction_deg: float) -> None:
    config = NormalEstimatorConfig(gamma1=1e5, gamma2=1e5, beta_per_s=5.0, max_beta_per_s=5.0, weighting="paper")
    velocity, force = straight_slide(direction_deg, 2.0)
    errors = angle_between_deg(run(config, velocity, force), PLANE.unit_normal)
    assert time_to_within(errors, 2.0) < 0.6  # docs/model.md §7: 0.20 s level, 0.42 s diagonal
    assert errors[-1] < 1e-3


@pytest.mark.parametrize("direction_deg", [0.0, 45.0])
def test_without_force_term_only_the_velocity_component_is_corrected(direction_deg: float) -> None:
    """gamma2 = 0: n converges to n(0) made orthogonal to pdot_c -- not to the normal (why eq. 29 exists)."""
    velocity, force = straight_slide(direction_deg, 3.0)
    errors = angle_between_deg(run(NormalEstimatorConfig(gamma2=0.0), velocity, force), PLANE.unit_normal)
    direction = velocity[0] / np.linalg.norm(velocity[0])
    projected = VERTICAL - (VERTICAL @ direction) * direction
    expected = float(angle_between_deg(projected, PLANE.unit_normal))  # 20.0 level, 14.43 diagonal
    assert expected == pytest.approx(20.0 if direction_deg == 0.0 else 14.43, abs=0.01)
    assert errors[-1] == pytest.approx(expected, abs=0.05)
    assert np.min(errors) > expected - 0.05


def test_noisy_sliding_still_converges() -> None:
    """2 mm/s velocity noise and 0.05 N force noise per axis (docs/model.md §7), 10 % of the regressors:
    the default gains track 10 1/s; the error stays below 2 deg, as with the slower law of docs/model.md §8."""
    rng = np.random.default_rng(11)
    velocity, force = straight_slide(45.0, 2.0)
    velocity = velocity + rng.normal(0.0, 0.002, velocity.shape)
    force = force + rng.normal(0.0, 0.05, force.shape)
    errors = angle_between_deg(run(NormalEstimatorConfig(), velocity, force), PLANE.unit_normal)
    assert np.max(errors[int(RATE_HZ) :]) < 2.0
    slow = NormalEstimatorConfig(gamma1=25.0, gamma2=25.0, beta_per_s=5.0, max_beta_per_s=5.0)
    assert np.max(angle_between_deg(run(slow, velocity, force), PLANE.unit_normal)[int(RATE_HZ) :]) < 2.0


def test_fixed_point_is_eigenvector_of_the_smallest_eigenvalue() -> None:
    """Regressors that fit no surface: n settles on argmin of n^T (gamma1 L1 + gamma2 L2) n."""
    velocities = np.array([[0.02, 0.0, 0.004], [0.0, 0.015, 0.0], [0.01, 0.01, -0.003]])
    forces = np.array([[0.0, 1.0, 2.0], [1.5, 0.0, 2.0], [-0.5, 0.5, 1.0]])
    cycles = 1500  # 9 s
    config = NormalEstimatorConfig(gamma1=25.0, gamma2=10.0, beta_per_s=2.0, max_beta_per_s=2.0, max_gamma1=25.0)  # constant gains
    estimator = NormalEstimator(config, initial_normal=VERTICAL)
    estimator.update(np.tile(velocities, (cycles, 1)), np.tile(forces, (cycles, 1)), np.ones(3 * cycles, bool), DT)
    state = estimator.state
    weighted = config.gamma1 * state.L1 + config.gamma2 * state.L2
    eigenvalues, eigenvectors = np.linalg.eigh(weighted)
    assert eigenvalues[0] > 0.05 * eigenvalues[1]  # a genuine full-rank case, not a common null vector
    assert eigenvalues[1] > 1.5 * eigenvalues[0]
    smallest = eigenvectors[:, 0] * np.sign(eigenvectors[:, 0] @ VERTICAL)
    assert angle_between_deg(state.normal, smallest) < 0.2


def test_hemisphere_follows_the_initial_estimate() -> None:
    velocity, force = straight_slide(45.0, 1.5)
    normals = run(NormalEstimatorConfig(), velocity, force, initial=-VERTICAL)
    assert angle_between_deg(normals[-1], -PLANE.unit_normal) < 0.05


def test_adaptation_freezes_out_of_contact_not_sliding_or_on_bad_samples() -> None:
    velocity, force = straight_slide(45.0, 0.4)
    estimator = NormalEstimator(NormalEstimatorConfig(), initial_normal=VERTICAL)
    estimator.update(velocity[:100], force[:100], np.ones(100, bool), DT)
    before = estimator.state
    in_contact = np.ones(100, bool)
    in_contact[:50] = False
    slow = velocity[100:].copy()
    slow[50:60] *= 0.01  # 0.2 mm/s: not sliding
    slow[60:70] = np.nan
    normals = estimator.update(slow, force[100:], in_contact, DT)
    np.testing.assert_array_equal(normals[:70], np.tile(before.normal, (70, 1)))
    after = estimator.state
    assert after.adapted_samples == before.adapted_samples + 30
    assert after.rejected_samples == 10
    assert angle_between_deg(after.normal, PLANE.unit_normal) < angle_between_deg(before.normal, PLANE.unit_normal)


def test_frozen_block_leaves_the_state_untouched() -> None:
    velocity, force = straight_slide(0.0, 0.2)
    estimator = NormalEstimator(NormalEstimatorConfig(), initial_normal=VERTICAL)
    estimator.update(velocity, force, np.ones(len(velocity), bool), DT)
    before = estimator.state
    estimator.update(velocity, force, np.zeros(len(velocity), bool), DT)
    after = estimator.state
    np.testing.assert_array_equal(after.L1, before.L1)
    np.testing.assert_array_equal(after.L2, before.L2)
    np.testing.assert_array_equal(after.normal, before.normal)


def test_blocks_and_reset_are_deterministic() -> None:
    velocity, force = straight_slide(45.0, 0.5)
    contact = np.ones(len(velocity), bool)
    estimator = NormalEstimator(NormalEstimatorConfig(), initial_normal=VERTICAL)
    whole = estimator.update(velocity, force, contact, DT)
    estimator.reset(VERTICAL)
    state = estimator.state
    np.testing.assert_array_equal(state.normal, VERTICAL)
    np.testing.assert_array_equal(state.L1, np.zeros((3, 3)))
    assert (state.adapted_samples, state.rejected_samples) == (0, 0)
    pieces = [estimator.update(velocity[i : i + 7], force[i : i + 7], contact[i : i + 7], DT) for i in range(0, len(velocity), 7)]
    np.testing.assert_array_equal(np.concatenate(pieces), whole)


def test_tracks_the_membrane_path() -> None:
    """Straight path at y = 25 mm, 12 mm/s over the 100 x 100 mm, 20 mm membrane (docs/model.md §7)."""
    membrane = MembraneSurface(MembraneConfig(scale_xy_m=0.05, scale_z_m=0.02, origin_m=(0.05, 0.05, 0.0)))
    t = np.arange(int(8.0 * RATE_HZ)) * DT
    x, y = 0.002 + 0.012 * t, np.full_like(t, 0.025)
    dz_dx, _ = membrane.gradient(x, y)
    velocity = 0.012 * np.column_stack([np.ones_like(t), np.zeros_like(t), dz_dx])
    true_normal = membrane.normal(x, y)
    tilt = angle_between_deg(true_normal, VERTICAL)
    assert 16.0 < tilt.min() and tilt.max() < 41.0  # "the true normal tilts 17-40 deg"
    force = coulomb_contact_force(true_normal, velocity)
    settled = t >= 0.5
    errors = angle_between_deg(run(NormalEstimatorConfig(), velocity, force), true_normal)[settled]
    assert errors.mean() < 2.5 and errors.max() < 6.0  # the paper's law at docs/model.md §8's gains: 3.8 / 7.9 deg
    errors_no_force = angle_between_deg(run(NormalEstimatorConfig(gamma2=0.0), velocity, force), true_normal)[settled]
    assert errors_no_force.mean() > 2.0 * errors.mean()


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"gamma1": -1.0}, "gamma1"),
        ({"gamma2": float("inf")}, "gamma2"),
        ({"beta_per_s": -0.1}, "beta_per_s"),
        ({"gamma1": 0.0, "gamma2": 0.0}, "gamma1 \\+ gamma2"),
        ({"eps_velocity_mps": 0.0}, "eps_velocity_mps"),
        ({"eps_eta_Nmps": -1.0}, "eps_eta_Nmps"),
        ({"min_sliding_speed_mps": float("nan")}, "min_sliding_speed_mps"),
        ({"weighting": "unit"}, "weighting"),
        ({"max_beta_per_s": -1.0}, "max_beta_per_s"),
        ({"prediction_error_ref": 0.0}, "prediction_error_ref"),
        ({"max_gamma1": -1.0}, "max_gamma1"),
        ({"force_rate_ref_N_s": 0.0}, "force_rate_ref_N_s"),
        ({"force_rate_time_s": float("nan")}, "force_rate_time_s"),
    ],
)
def test_config_errors_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=f"NormalEstimatorConfig.{field}"):
        NormalEstimatorConfig(**kwargs)


def test_bad_arguments_are_rejected() -> None:
    estimator = NormalEstimator()
    ok = np.zeros((4, 3))
    with pytest.raises(ValueError, match="contact_velocity_mps"):
        estimator.update(np.zeros((4, 2)), ok, np.ones(4, bool), DT)
    with pytest.raises(ValueError, match="contact_force_N"):
        estimator.update(ok, np.zeros((3, 3)), np.ones(4, bool), DT)
    with pytest.raises(ValueError, match="in_contact"):
        estimator.update(ok, ok, np.ones(5, bool), DT)
    with pytest.raises(ValueError, match="dt_s"):
        estimator.update(ok, ok, np.ones(4, bool), 0.0)
    with pytest.raises(ValueError, match="initial_normal"):
        estimator.reset(np.zeros(3))


def test_adaptive_forgetting_re_converges_faster_after_a_crease() -> None:
    """The normal jumps by 30 deg (a crease between two planes): the shortened memory lets go of the old
    tangent plane; with constant forgetting the old regressors hold the estimate back."""
    second = PlaneSurface.tilted(30.0, level_direction=(0.0, 1.0, 0.0))
    first_v, first_f = straight_slide(0.0, 1.0)
    level = np.array([0.0, 1.0, 0.0])
    velocity = np.tile(0.02 * level, (500, 1))
    force = coulomb_contact_force(second.unit_normal, velocity)
    velocity, force = np.vstack([first_v, velocity]), np.vstack([first_f, force])
    truth = np.vstack([np.tile(PLANE.unit_normal, (500, 1)), np.tile(second.unit_normal, (500, 1))])

    def settle(config: NormalEstimatorConfig) -> float:
        errors = angle_between_deg(run(config, velocity, force), truth)[500:]
        return time_to_within(errors, 5.0)

    adaptive, constant = NormalEstimatorConfig(), NormalEstimatorConfig(max_beta_per_s=NormalEstimatorConfig().beta_per_s)
    assert settle(adaptive) < 0.8 * settle(constant)


def test_scheduled_gamma1_speeds_up_the_fall_line() -> None:
    """Sliding down the fall line only eq. 27 sees the tilt (eta stays perpendicular to n): the schedule
    raises gamma1 while n . pdot_c stays off zero at a steady force, and the 2 deg target is met."""
    uphill = np.cross(PLANE.unit_normal, np.array([1.0, 0.0, 0.0]))
    velocity = np.tile(0.012 * uphill, (int(RATE_HZ), 1))
    force = coulomb_contact_force(PLANE.unit_normal, velocity)
    scheduled = time_to_within(angle_between_deg(run(NormalEstimatorConfig(), velocity, force), PLANE.unit_normal), 2.0)
    constant = NormalEstimatorConfig(max_gamma1=NormalEstimatorConfig().gamma1)
    unscheduled = time_to_within(angle_between_deg(run(constant, velocity, force), PLANE.unit_normal), 2.0)
    assert scheduled < 0.3 < unscheduled


def test_pressing_holds_the_gamma1_schedule_back() -> None:
    """A force controller pressing along the estimate: pdot_c gets a 2 Hz component along n while |f|
    swings with it (the contact giving way). Without the force-rate factor (a huge force_rate_ref) the
    schedule follows the pressing; the factor takes most of that back towards the constant gamma1's error."""
    t = np.arange(int(2.0 * RATE_HZ)) * DT
    level = np.array([1.0, 0.0, 0.0])
    pressing = 0.002 * np.sin(2 * np.pi * 2.0 * t)  # m/s along n
    velocity = 0.008 * level + pressing[:, None] * PLANE.unit_normal
    force = coulomb_contact_force(PLANE.unit_normal, 0.008 * np.tile(level, (len(t), 1)))
    force *= (1.0 + 0.2 * np.cos(2 * np.pi * 2.0 * t))[:, None]  # |f| rate ~5 N/s

    def mean_error(config: NormalEstimatorConfig) -> float:
        errors = angle_between_deg(run(config, velocity, force, initial=PLANE.unit_normal), PLANE.unit_normal)
        return float(errors[int(0.5 * RATE_HZ):].mean())

    default = NormalEstimatorConfig()
    constant = mean_error(NormalEstimatorConfig(max_gamma1=default.gamma1))
    ungated = mean_error(NormalEstimatorConfig(force_rate_ref_N_s=1e6))
    assert ungated > 2.0 * constant
    assert mean_error(default) - constant < 0.4 * (ungated - constant)


def test_one_step_of_the_flow_is_the_matrix_exponential_to_round_off():
    """e^{-A dt} n / |.| (eq. 30 with A held) against the eigen-decomposition, from A = 0 to steps
    with dt tr A up to ~20, where the series is summed over several parts of the step."""
    from flexserve.estimation.normal import _flow

    rng = np.random.default_rng(11)
    for scale in [0.0, *np.logspace(-6, 4, 60)]:
        factor = rng.normal(size=(3, int(rng.integers(1, 4))))
        matrix = factor @ factor.T * scale  # positive semi-definite, rank 1 to 3
        start = rng.normal(size=3)
        start /= np.linalg.norm(start)
        eigenvalues, vectors = np.linalg.eigh(matrix)
        expected = vectors @ (np.exp(-(eigenvalues - eigenvalues.min()) * DT) * (vectors.T @ start))  # scaled: direction only
        upper = [matrix[0, 0], matrix[0, 1], matrix[0, 2], matrix[1, 1], matrix[1, 2], matrix[2, 2]]
        np.testing.assert_allclose(_flow(upper, *start, DT), expected / np.linalg.norm(expected), atol=1e-13)
