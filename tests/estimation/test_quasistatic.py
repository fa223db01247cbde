"""Quasi-static WLS estimator: statics against the FE model, noise prediction, and the full chain on an
N = 10 plant (sensor noise + bias → tare → 7812 → 500 Hz decimation → mount → estimate)."""

from functools import cache

import numpy as np

from flexserve.estimation.estimator import RootReactionBlock
import pytest
from scipy.spatial.transform import Rotation

from flexserve.estimation.decimation import Decimator
from flexserve.estimation.quasistatic import QuasiStaticEstimator, WrenchNoise, root_reaction_covariance
from flexserve.estimation.result import DeflectionEstimate
from flexserve.estimation.tare import tare
from flexserve.model import BeamModel, BeamParameters, ToolMount
from flexserve.sim.beam_plant import BeamPlant
from flexserve.sim.sensor import ForceTorqueSensor, SensorNoise

pytestmark = pytest.mark.unit

SENSOR_RATE_HZ = 7812.0
ESTIMATION_RATE_HZ = 500.0
FORCE_START_S = 0.5  # force-free tare window before this
SETTLE_S = 0.2  # errors are taken from FORCE_START_S + SETTLE_S on
AXIA80 = (0.02, 0.0005)  # assumed per-sample noise, docs/model.md §5 [N, N·m]
DATASHEET_M20 = (0.125, 0.0075)  # third-party Axia80-M20 resolution [N, N·m]
NEGLIGIBLE = (1e-9, 1e-9)  # "noise-free": isolates the quasi-static model error
DEFAULT_MOUNT = ToolMount()
TILTED_MOUNT = ToolMount(
    sensor_to_nozzle_rotvec=tuple(Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_rotvec()),
    sensor_to_nozzle_offset_m=(0.01, -0.02, 0.06),
)



def inputs(root_reaction, axial_force_N) -> RootReactionBlock:
    """Every sample usable."""
    p = np.asarray(axial_force_N)
    return RootReactionBlock(np.asarray(root_reaction), p, np.ones(p.shape[:1], bool))

def rms(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(np.square(x), axis=0))


def quasi_static(mount: ToolMount, noise: WrenchNoise, samples_per_estimate: float) -> QuasiStaticEstimator:
    """The default estimator on the paper's one-element model (the plant has ten)."""
    return QuasiStaticEstimator(BeamModel(BeamParameters()), mount, noise, samples_per_estimate)


@cache
def plant_response(compression_N: float, duration_s: float):
    """The N = 10 plant at 7812 Hz under 1 N, 1 Hz (plane y: +sin, plane z: -sin) from FORCE_START_S."""
    t = np.arange(1, int(duration_s * SENSOR_RATE_HZ) + 1) / SENSOR_RATE_HZ
    loaded = t >= FORCE_START_S
    wave = np.where(loaded, np.sin(2 * np.pi * (t - FORCE_START_S)), 0.0)
    return BeamPlant(sample_rate_hz=SENSOR_RATE_HZ).step_block(
        np.stack([wave, -wave], axis=1), np.where(loaded, compression_N, 0.0)
    )


@cache
def run_chain(
    noise_std: tuple[float, float],
    compression_N: float,
    *,
    make_estimator=quasi_static,
    mount: ToolMount = DEFAULT_MOUNT,
    ignore_axial_force: bool = False,
    duration_s: float = 3.0,
    seed: int = 7,
) -> dict[str, np.ndarray]:
    """:func:`plant_response` read by a noisy, biased sensor through ``mount``, tared, decimated and
    estimated by ``make_estimator(mount, noise, samples_per_estimate)``. Returns the RMS errors per plane
    in % of the truth's RMS (truth averaged over the same windows) and the predicted noise."""
    truth = plant_response(compression_N, duration_s)
    n = truth.axial_force_N.shape[0]
    t = np.arange(1, n + 1) / SENSOR_RATE_HZ
    loaded = t >= FORCE_START_S
    force_s, torque_s = mount.root_to_wrench(truth.root_reaction, truth.axial_force_N)
    sensor = ForceTorqueSensor(SensorNoise(force_sigma_N=noise_std[0], torque_sigma_Nm=noise_std[1], seed=seed))
    readings = sensor.read(np.hstack([force_s, torque_s]), t)

    offset = tare(readings[~loaded])
    decimator = Decimator(SENSOR_RATE_HZ, ESTIMATION_RATE_HZ)
    estimator = make_estimator(mount, WrenchNoise(*noise_std), decimator.samples_per_output)
    # The decimator sees the truth as extra columns so that it is averaged over the same windows.
    blocks, start, sizes = [], 0, np.random.default_rng(seed).integers(16, 71, size=n)
    for size in sizes:
        if start >= n:
            break
        stop = min(n, start + int(size))
        block = decimator.process(
            np.hstack(
                [
                    offset.remove(readings[start:stop]),
                    truth.tip_deflection_m[start:stop],
                    truth.tip_force_N[start:stop],
                    truth.qdot[start:stop, :, -2],
                ]
            ),
            times=t[start:stop],
        )
        q_m, p = mount.wrench_to_root(block.values[:, :3], block.values[:, 3:6])
        blocks.append((block, estimator.estimate(inputs(q_m, np.zeros_like(p) if ignore_axial_force else p)), p))
        start = stop
    lag = estimator.lag_steps  # a smoother's estimate i describes window i - lag
    estimate = DeflectionEstimate.concatenate([e for _, e, _ in blocks])
    estimate = estimate.rows(slice(lag, None))
    windows = np.concatenate([b.values for b, _, _ in blocks])[: estimate.n_samples]
    times = np.concatenate([b.times for b, _, _ in blocks])[: estimate.n_samples]
    p_measured = np.concatenate([p for _, _, p in blocks])[: estimate.n_samples]
    scored = times >= FORCE_START_S + SETTLE_S
    true_w, true_f, true_rate = windows[scored, 6:8], windows[scored, 8:10], windows[scored, 10:12]
    predicted = estimator.predicted_noise(p_measured[scored])
    return {
        "deflection_pct": 100 * rms(estimate.tip_deflection_m[scored] - true_w) / rms(true_w),
        "force_pct": 100 * rms(estimate.tip_force_N[scored] - true_f) / rms(true_f),
        "force_error_N": rms(estimate.tip_force_N[scored] - true_f),
        "tip_rate_pct": 100 * rms(estimate.qdot[scored, :, -2] - true_rate) / rms(true_rate),
        "predicted_force_std_N": predicted.tip_force_std_N.mean(axis=0),
        "p_measured_N": p_measured[scored].mean(),
    }


# --- statics -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_elements", [1, 3, 10])
def test_root_gain_is_shear_and_p_delta_moment(n_elements):
    """G(p) = K_m(p) K(p)⁻¹ e = -(1, L + p c(p)), c(p) the FE tip compliance, for tension and compression."""
    model = BeamModel(BeamParameters(n_elements=n_elements))
    estimator = QuasiStaticEstimator(model, ToolMount())
    p = np.array([-20.0, 0.0, 5.0, 15.0])
    direct = np.array([model.root_stiffness(pi) @ np.linalg.solve(model.stiffness(pi), model.tip_input) for pi in p])
    compliance = np.array([model.tip_compliance(pi) for pi in p])
    np.testing.assert_allclose(estimator.root_gain(p), direct, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(estimator.tip_compliance(p), compliance, rtol=1e-9)
    np.testing.assert_allclose(estimator.root_gain(p)[:, 0], -1.0, rtol=1e-9)
    np.testing.assert_allclose(estimator.root_gain(p)[:, 1], -(model.length_m + p * compliance), rtol=1e-9)
    np.testing.assert_allclose(
        estimator.static_influence(p), [model.static_deflection(1.0, pi) for pi in p], rtol=1e-9, atol=1e-15
    )
    params = model.params
    assert compliance[1] == pytest.approx(params.length_m**3 / (3 * params.bending_stiffness_Nm2), rel=1e-9)


def test_noise_free_static_loads_are_recovered_by_a_coarser_model():
    """Static (f_y, f_z, p) on an N = 10 beam, read through a tilted mount, inverted by an N = 1 estimator."""
    fine = BeamModel(BeamParameters(n_elements=10))
    rng = np.random.default_rng(11)
    forces = rng.uniform(-2, 2, size=(50, 2))
    p = rng.uniform(-10, 8, size=50)
    q = np.array([[fine.static_deflection(f, pi) for f in fi] for fi, pi in zip(forces, p)])
    q_m = np.einsum("nij,nkj->nki", np.array([fine.root_stiffness(pi) for pi in p]), q)
    force_s, torque_s = TILTED_MOUNT.root_to_wrench(q_m, p)
    q_m_read, p_read = TILTED_MOUNT.wrench_to_root(force_s, torque_s)
    static = QuasiStaticEstimator(BeamModel(BeamParameters()), TILTED_MOUNT, force_rate_time_s=None)  # loads, not a time series
    estimate = static.estimate(inputs(q_m_read, p_read))
    np.testing.assert_allclose(estimate.axial_force_N, p, rtol=1e-12, atol=1e-12)
    # Force and deflection are exact up to the N = 1 beam-column error (< 2e-3 at p = 0.35 P_cr).
    np.testing.assert_allclose(estimate.tip_force_N, forces, rtol=2e-3, atol=1e-12)
    np.testing.assert_allclose(estimate.tip_deflection_m, q[:, :, -2], rtol=2e-3, atol=1e-12)
    np.testing.assert_array_equal(estimate.qdot, 0.0)
    assert estimate.q.shape == (50, 2, 2)


def test_predicted_noise_matches_monte_carlo_and_beats_the_force_channel_alone():
    """Pure sensor noise through a tilted, offset mount: empirical std of F̂ equals sqrt(diag (HᵀWH)⁻¹)."""
    noise = WrenchNoise(*AXIA80)
    n = 40_000
    rng = np.random.default_rng(12)
    force_s = rng.standard_normal((n, 3)) * noise.force_std_N
    torque_s = rng.standard_normal((n, 3)) * noise.torque_std_Nm
    q_m, _ = TILTED_MOUNT.wrench_to_root(force_s, torque_s)
    estimator = QuasiStaticEstimator(BeamModel(BeamParameters()), TILTED_MOUNT, noise)
    p = np.full(n, 5.0)
    estimate = estimator.estimate(inputs(q_m, p))
    predicted = estimator.predicted_noise(p)
    np.testing.assert_allclose(estimate.tip_force_N.std(axis=0), predicted.tip_force_std_N[0], rtol=0.03)
    np.testing.assert_allclose(estimate.tip_deflection_m.std(axis=0), predicted.tip_deflection_std_m[0], rtol=0.03)
    # Either channel alone (shear F = -R_w, or moment F = -R_theta / (L + p c)) is noisier.
    lever = -estimator.root_gain(p[:1])[0, 1]
    for single_channel in (-q_m[:, :, 0], -q_m[:, :, 1] / lever):
        assert np.all(single_channel.std(axis=0) > 1.05 * estimate.tip_force_N.std(axis=0))
    # Averaging r samples divides the covariance by r.
    np.testing.assert_allclose(
        root_reaction_covariance(TILTED_MOUNT, noise, 15.624) * 15.624, root_reaction_covariance(TILTED_MOUNT, noise)
    )


def test_compression_beyond_the_limit_is_clipped():
    model = BeamModel(BeamParameters())
    estimator = QuasiStaticEstimator(model, ToolMount(), max_compression_fraction=0.8)
    p = np.array([0.0, 0.79, 0.81, 2.0]) * model.buckling_load_N()
    estimate = estimator.estimate(inputs(np.tile([[-1.0, -0.02]], (4, 2, 1)), p))
    assert np.all(np.isfinite(estimate.q))
    np.testing.assert_allclose(estimate.axial_force_N[2:], 0.8 * model.buckling_load_N())


def test_bad_shapes_and_config_raise_with_the_name():
    estimator = QuasiStaticEstimator(BeamModel(BeamParameters()), ToolMount())
    with pytest.raises(ValueError, match="root_reaction"):
        estimator.estimate(inputs(np.zeros((3, 2)), np.zeros(3)))
    with pytest.raises(ValueError, match="axial_force_N"):
        estimator.estimate(inputs(np.zeros((3, 2, 2)), np.zeros((3, 1))))
    with pytest.raises(ValueError, match="max_compression_fraction"):
        QuasiStaticEstimator(BeamModel(BeamParameters()), ToolMount(), max_compression_fraction=1.0)
    with pytest.raises(ValueError, match="force_std_N"):
        WrenchNoise(force_std_N=0.0)


def test_tare_removes_bias_and_measures_noise():
    rng = np.random.default_rng(13)
    bias = np.array([0.3, -0.2, 0.5, 0.004, -0.003, 0.001])
    sigma = np.array([0.02] * 3 + [0.0005] * 3)
    readings = bias + rng.standard_normal((4000, 6)) * sigma
    offset = tare(readings)
    assert np.all(np.abs(offset.bias - bias) < 4 * sigma / np.sqrt(4000))
    np.testing.assert_allclose(offset.noise_std, sigma, rtol=0.05)
    np.testing.assert_allclose(offset.remove(readings).mean(axis=0), 0.0, atol=1e-15)
    with pytest.raises(ValueError, match="force_free_samples"):
        tare(np.array([[np.nan] * 6, [0.0] * 6]))
    with pytest.raises(ValueError, match="channels"):
        offset.remove(np.zeros((2, 3)))


# --- the full chain on the N = 10 plant --------------------------------------------------------------


def assert_error_is_predicted_noise_plus_model_error(result, compression_N, mount):
    """RMS error² ≈ (noise std the weights predict)² + (noise-free model error)², within 20 %."""
    model_error = run_chain(NEGLIGIBLE, compression_N, mount=mount)["force_error_N"]
    np.testing.assert_allclose(result["force_error_N"], np.hypot(result["predicted_force_std_N"], model_error), rtol=0.2)


@pytest.mark.parametrize("compression_N", [0.0, 5.0])
def test_quasi_static_model_error_at_1_hz_is_small(compression_N):
    """Noise-free, the only error left is the ignored inertia and motion-based damping load
    (alpha_M ∫ẇ dx ≈ 2 mN amplitude at 1 Hz): <= 0.15 % in deflection, <= 0.3 % in force."""
    result = run_chain(NEGLIGIBLE, compression_N)
    print(f"\nnoise-free, p = {compression_N} N: {result}")
    assert np.all(result["deflection_pct"] <= 0.15)
    assert np.all(result["force_pct"] <= 0.3)


@pytest.mark.parametrize("compression_N", [0.0, 5.0])
@pytest.mark.parametrize(
    "mount",
    [ToolMount(), ToolMount(sensor_to_nozzle_offset_m=(0.0, 0.0, 0.0)), TILTED_MOUNT],
    ids=["offset", "at-root", "tilted"],
)
def test_axia80_noise_meets_the_targets(compression_N, mount):
    """Axia80-class noise + bias, 7812 → 500 Hz: deflection RMS error <= 1.5 %, force <= 2 % per plane."""
    result = run_chain(AXIA80, compression_N, mount=mount)
    print(f"\nAxia80 noise, p = {compression_N} N, {mount.sensor_to_nozzle_offset_m}: {result}")
    assert result["p_measured_N"] == pytest.approx(compression_N, abs=0.01)
    assert np.all(result["deflection_pct"] <= 1.5)
    assert np.all(result["force_pct"] <= 2.0)
    assert_error_is_predicted_noise_plus_model_error(result, compression_N, mount)


def test_ignoring_the_axial_force_is_clearly_worse():
    """At p = 5 N (0.22 P_cr) the tip compliance is 27 % higher than at p = 0: the p = 0 model misses it."""
    with_p = run_chain(AXIA80, 5.0)
    without_p = run_chain(AXIA80, 5.0, ignore_axial_force=True)
    print(f"\np = 5 N: with p {with_p['deflection_pct']} %, ignoring p {without_p['deflection_pct']} % (deflection)")
    assert np.all(without_p["deflection_pct"] > 10.0)
    assert np.all(without_p["deflection_pct"] > 10 * with_p["deflection_pct"])
    assert np.all(without_p["force_pct"] > 2.0)


def test_datasheet_noise_degrades_gracefully():
    """At the coarser Axia80-M20 datasheet noise (0.125 N, 0.0075 N·m) the error grows ~10x, still bounded."""
    for compression_N in (0.0, 5.0):
        result = run_chain(DATASHEET_M20, compression_N)
        print(f"\ndatasheet noise, p = {compression_N} N: {result}")
        assert np.all(result["deflection_pct"] <= 6.0)
        assert np.all(result["force_pct"] <= 6.0)
        assert_error_is_predicted_noise_plus_model_error(result, compression_N, ToolMount())


def test_deflection_estimate_checks_shapes_and_concatenates():
    zeros = np.zeros
    block = DeflectionEstimate(zeros((3, 2, 4)), zeros((3, 2, 4)), zeros((3, 2)), np.ones((3, 2)), zeros(3))
    joined = DeflectionEstimate.concatenate([block, block])
    assert (joined.n_samples, joined.n_dof) == (6, 4)
    np.testing.assert_array_equal(joined.tip_force_N, 1.0)
    with pytest.raises(ValueError, match="qdot"):
        DeflectionEstimate(zeros((3, 2, 4)), zeros((3, 2, 2)), zeros((3, 2)), zeros((3, 2)), zeros(3))
    with pytest.raises(ValueError, match="q:"):
        DeflectionEstimate(zeros((3, 2, 3)), zeros((3, 2, 3)), zeros((3, 2)), zeros((3, 2)), zeros(3))
    with pytest.raises(ValueError, match="axial_force_N"):
        DeflectionEstimate(zeros((3, 2, 4)), zeros((3, 2, 4)), zeros((3, 2)), zeros((3, 2)), zeros((3, 1)))
    with pytest.raises(ValueError, match="at least one"):
        DeflectionEstimate.concatenate([])
