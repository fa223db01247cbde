"""Kalman filter on an N = 5 FE model against the N = 10 plant, through the same chain as the
quasi-static estimator (noise + bias → tare → 7812 → 500 Hz → mount → estimate)."""

import numpy as np
import pytest
from test_quasistatic import AXIA80, DATASHEET_M20, NEGLIGIBLE, inputs, run_chain

from flexserve.estimation.kalman import KalmanConfig, KalmanEstimator
from flexserve.estimation.quasistatic import QuasiStaticEstimator, WrenchNoise
from flexserve.model import BeamModel, BeamParameters, ToolMount

pytestmark = pytest.mark.unit

FIVE_ELEMENTS = BeamModel(BeamParameters(n_elements=5))
RANDOM_WALK = KalmanConfig(force_rate_random_walk_N2_s3=None, force_random_walk_N2_s=1.0, smoothing_lag_steps=0)  # docs/model.md §5, causal


def kalman(mount: ToolMount, noise: WrenchNoise, samples_per_estimate: float) -> KalmanEstimator:
    """Default tuning: integrated random-walk force, fixed-lag smoother."""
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


def _static_inversion(mount: ToolMount, noise: WrenchNoise, samples_per_estimate: float) -> QuasiStaticEstimator:
    return QuasiStaticEstimator(BeamModel(BeamParameters()), mount, noise, samples_per_estimate, force_rate_time_s=None)


def test_noise_free_error_is_far_below_the_static_model_error():
    """The filter models inertia and damping, which the static inversion ignores (the quasi-static
    estimator's default damping correction takes the first-order part of it: it lands in between)."""
    result = run_chain(NEGLIGIBLE, 5.0, make_estimator=kalman)
    static = run_chain(NEGLIGIBLE, 5.0, make_estimator=_static_inversion)
    corrected = run_chain(NEGLIGIBLE, 5.0)
    print(f"\nnoise-free p = 5 N: Kalman {result}\nstatic {static}\nquasi-static, corrected {corrected}")
    assert np.all(result["deflection_pct"] <= 0.02)
    assert np.all(result["force_pct"] <= 0.1)
    assert np.all(result["force_pct"] < static["force_pct"] / 2)
    assert np.all(corrected["force_pct"] < static["force_pct"] / 2)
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
    estimate = estimator.estimate(inputs(np.tile(reaction, (n, 1, 1)), np.full(n, compression_N)))
    np.testing.assert_allclose(estimate.tip_force_N[-1], forces, rtol=1e-6)
    np.testing.assert_allclose(estimate.q[-1], q_static, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(estimate.qdot[-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(estimate.axial_force_N[estimator.lag_steps :], compression_N)  # p of the delayed estimate


def test_filter_is_stable_and_noisier_when_tuned_faster():
    slow = KalmanEstimator(FIVE_ELEMENTS, ToolMount(), config=KalmanConfig(force_rate_random_walk_N2_s3=10.0))
    fast = KalmanEstimator(FIVE_ELEMENTS, ToolMount(), config=KalmanConfig(force_rate_random_walk_N2_s3=1e4))
    for estimator in (slow, fast):
        schedule = estimator._schedule(3.0)
        error_dynamics = (np.eye(schedule.gain.shape[0]) - schedule.gain @ schedule.output) @ schedule.transition
        assert np.max(np.abs(np.linalg.eigvals(error_dynamics))) < 1.0
    p = np.array([0.0, 3.0])
    assert np.all(fast.predicted_noise(p).tip_force_std_N > 1.3 * slow.predicted_noise(p).tip_force_std_N)


def test_reset_clipping_and_bad_config():
    estimator = KalmanEstimator(FIVE_ELEMENTS, ToolMount(), config=KalmanConfig(smoothing_lag_steps=0))
    first = estimator.estimate(inputs(np.full((3, 2, 2), -0.01), np.array([0.0, 100.0, 0.0])))
    assert first.axial_force_N[1] == pytest.approx(estimator.max_compression_N)
    estimator.reset()
    again = estimator.estimate(inputs(np.full((3, 2, 2), -0.01), np.array([0.0, 100.0, 0.0])))
    np.testing.assert_array_equal(first.q, again.q)
    with pytest.raises(ValueError, match="root_reaction"):
        estimator.estimate(inputs(np.zeros((3, 4)), np.zeros(3)))
    with pytest.raises(ValueError, match="smoothing_lag_steps"):
        KalmanConfig(smoothing_lag_steps=-1)
    with pytest.raises(ValueError, match="exactly one"):
        KalmanConfig(force_random_walk_N2_s=1.0)
    with pytest.raises(ValueError, match="force_rate_random_walk_N2_s3"):
        KalmanConfig(force_rate_random_walk_N2_s3=-1.0)
    with pytest.raises(ValueError, match="estimation_rate_hz"):
        KalmanEstimator(FIVE_ELEMENTS, ToolMount(), estimation_rate_hz=0.0)


def _tip_force_errors(test, config):
    """Through the pipeline (tare, 7812 → 500 Hz, mount): RMS force error in % and, for a step, the
    time from the step until the estimate stays within 2 % (in the estimates' own time stamps)."""
    from flexserve.core.pipeline import PipelineConfig
    from flexserve.reproduce import run_pipeline_on_tip_force
    from flexserve.sim.tip_force_test import relative_rms_error_pct, run_tip_force_test

    run = run_tip_force_test(test)
    time_s, estimates = run_pipeline_on_tip_force(run, PipelineConfig(estimators=("kalman",), kalman=config))
    force = estimates["kalman"].tip_force_N[:, 0]
    truth = np.interp(time_s, run.time_s, run.tip_force_N[:, 0])
    if run.step_s is None:
        judged = time_s >= run.force_start_s + 0.2
        return relative_rms_error_pct(force[judged], truth[judged])
    outside = (time_s >= run.step_s) & (np.abs(force - test.amplitude_N) > 0.02 * test.amplitude_N)
    return float(time_s[outside].max() - run.step_s) if outside.any() else 0.0


@pytest.mark.parametrize("frequency_hz, target_pct", [(5.0, 1.0), (20.0, 3.0)])
def test_smoother_tracks_fast_tip_forces(frequency_hz, target_pct):
    """Issue 13: <= 1 % at 5 Hz and <= 3 % at 20 Hz with Axia80-class noise (N = 2 model, 10-element plant)."""
    from flexserve.sim.sensor import SensorNoise
    from flexserve.sim.tip_force_test import TipForceTest

    test = TipForceTest(frequency_hz=frequency_hz, duration_s=1.5, noise=SensorNoise(seed=4))
    assert _tip_force_errors(test, KalmanConfig()) <= target_pct
    # the causal filter with the same tuning lags (or passes noise) where the smoother does not
    assert _tip_force_errors(test, KalmanConfig(smoothing_lag_steps=0)) > _tip_force_errors(test, KalmanConfig())


def test_smoother_settles_a_2_N_step_within_50_ms_including_its_lag():
    from flexserve.sim.sensor import SensorNoise
    from flexserve.sim.tip_force_test import TipForceTest

    config = KalmanConfig()
    settle_s = _tip_force_errors(TipForceTest(waveform="step", amplitude_N=2.0, duration_s=1.5, noise=SensorNoise(seed=4)), config)
    assert settle_s + config.smoothing_lag_steps / 500.0 <= 0.05
