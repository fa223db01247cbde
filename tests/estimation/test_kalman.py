"""Kalman filter on an N = 5 FE model against the N = 10 plant, through the same chain as the
quasi-static estimator (noise + bias → tare → 7812 → 500 Hz → mount → estimate)."""

import numpy as np
import pytest
from test_quasistatic import AXIA80, DATASHEET_M20, NEGLIGIBLE, run_chain

from flexserve.estimation.kalman import KalmanConfig, KalmanEstimator
from flexserve.estimation.quasistatic import WrenchNoise
from flexserve.model import BeamModel, BeamParameters, ToolMount

FIVE_ELEMENTS = BeamModel(BeamParameters(n_elements=5))
RANDOM_WALK = KalmanConfig(force_rate_random_walk_N2_s3=None, force_random_walk_N2_s=1.0)  # model-notes §5


def kalman(mount: ToolMount, noise: WrenchNoise, samples_per_estimate: float) -> KalmanEstimator:
    """Default tuning: integrated random-walk force, qdd = 100 N²/s³."""
    return KalmanEstimator(FIVE_ELEMENTS, mount, noise, 500.0, samples_per_estimate)


def kalman_random_walk(mount: ToolMount, noise: WrenchNoise, samples_per_estimate: float) -> KalmanEstimator:
    return KalmanEstimator(FIVE_ELEMENTS, mount, noise, 500.0, samples_per_estimate, RANDOM_WALK)


@pytest.mark.parametrize("compression_N", [0.0, 5.0])
def test_axia80_noise_meets_the_targets(compression_N):
    result = run_chain(AXIA80, compression_N, make_estimator=kalman)
    print(f"\nKalman, Axia80 noise, p = {compression_N} N: {result}")
    assert np.all(result["deflection_pct"] <= 1.5)
    assert np.all(result["force_pct"] <= 2.0)
    # The velocity state is a usable tip rate (truth: 3.4 mm/s amplitude) for the contact velocity.
    assert np.all(result["tip_rate_pct"] <= 25.0)


def test_noise_free_error_is_far_below_the_quasi_static_model_error():
    """The filter models inertia and damping, which the quasi-static inversion ignores."""
    result = run_chain(NEGLIGIBLE, 5.0, make_estimator=kalman)
    quasi_static = run_chain(NEGLIGIBLE, 5.0)
    print(f"\nnoise-free p = 5 N: Kalman {result}\nquasi-static {quasi_static}")
    assert np.all(result["deflection_pct"] <= 0.02)
    assert np.all(result["force_pct"] <= 0.1)
    assert np.all(result["force_pct"] < quasi_static["force_pct"] / 2)
    assert np.all(result["tip_rate_pct"] <= 4.0)


def test_plain_random_walk_force_lags_one_period_and_misses_the_force_target():
    """Why the default is the integrated random walk: with Ḟ = w the force estimate trails by ~1/500 s
    (2π·1 Hz·2 ms ≈ 1.3 %) even without noise, and a large qd then fits noise as vibration."""
    noise_free = run_chain(NEGLIGIBLE, 0.0, make_estimator=kalman_random_walk)
    noisy = run_chain(AXIA80, 0.0, make_estimator=kalman_random_walk)
    print(f"\nrandom-walk Kalman: noise-free {noise_free}\nAxia80 {noisy}")
    assert np.all(noise_free["force_pct"] > 0.5)
    assert np.all(noisy["force_pct"] > 2.0)
    assert np.all(noisy["force_pct"] > 3 * run_chain(AXIA80, 0.0, make_estimator=kalman)["force_pct"])


def test_datasheet_noise_degrades_gracefully():
    for compression_N in (0.0, 5.0):
        result = run_chain(DATASHEET_M20, compression_N, make_estimator=kalman)
        print(f"\nKalman, datasheet noise, p = {compression_N} N: {result}")
        assert np.all(result["deflection_pct"] <= 3.0)
        assert np.all(result["force_pct"] <= 3.0)


@pytest.mark.parametrize("compression_N", [-8.0, 0.0, 6.0])
def test_converges_to_the_static_solution_of_its_schedule(compression_N):
    """Constant static reactions G(p) F in: the state settles on q = K(p)⁻¹ e F, q̇ = 0, F̂ = F."""
    model = FIVE_ELEMENTS
    forces = np.array([0.7, -0.4])
    q_static = np.array([model.static_deflection(f, compression_N) for f in forces])
    reaction = np.einsum("ij,kj->ki", model.root_stiffness(compression_N), q_static)
    estimator = KalmanEstimator(model, ToolMount(), WrenchNoise(*AXIA80), 500.0, 15.624)
    n = 1500
    estimate = estimator.estimate(np.tile(reaction, (n, 1, 1)), np.full(n, compression_N))
    np.testing.assert_allclose(estimate.tip_force_N[-1], forces, rtol=1e-6)
    np.testing.assert_allclose(estimate.q[-1], q_static, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(estimate.qdot[-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(estimate.axial_force_N, compression_N)


def test_filter_is_stable_and_noisier_when_tuned_faster():
    slow = KalmanEstimator(FIVE_ELEMENTS, ToolMount(), config=KalmanConfig(force_rate_random_walk_N2_s3=10.0))
    fast = KalmanEstimator(FIVE_ELEMENTS, ToolMount(), config=KalmanConfig(force_rate_random_walk_N2_s3=1e4))
    for estimator in (slow, fast):
        schedule = estimator._schedule(3.0)
        error_dynamics = (np.eye(schedule.gain.shape[0]) - schedule.gain @ schedule.output) @ schedule.transition
        assert np.max(np.abs(np.linalg.eigvals(error_dynamics))) < 1.0
    p = np.array([0.0, 3.0])
    assert np.all(fast.predicted_noise(p).tip_force_std_N > 2 * slow.predicted_noise(p).tip_force_std_N)


def test_reset_clipping_and_bad_config():
    estimator = KalmanEstimator(FIVE_ELEMENTS, ToolMount())
    first = estimator.estimate(np.full((3, 2, 2), -0.01), np.array([0.0, 100.0, 0.0]))
    assert estimator.clipped_samples == 1
    estimator.reset()
    again = estimator.estimate(np.full((3, 2, 2), -0.01), np.array([0.0, 100.0, 0.0]))
    np.testing.assert_array_equal(first.q, again.q)
    with pytest.raises(ValueError, match="root_reaction"):
        estimator.estimate(np.zeros((3, 4)), np.zeros(3))
    with pytest.raises(ValueError, match="exactly one"):
        KalmanConfig(force_random_walk_N2_s=1.0)
    with pytest.raises(ValueError, match="force_rate_random_walk_N2_s3"):
        KalmanConfig(force_rate_random_walk_N2_s3=-1.0)
    with pytest.raises(ValueError, match="estimation_rate_hz"):
        KalmanEstimator(FIVE_ELEMENTS, ToolMount(), estimation_rate_hz=0.0)
