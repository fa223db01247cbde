"""The block pipeline end to end on the fine plant: tare, mapping, decimation, estimators, validity."""

import numpy as np
from scipy.spatial.transform import Rotation

from flexserve.devices.rdt import is_saturated
import pytest

pytestmark = pytest.mark.unit

from flexserve.core.pipeline import EstimationPipeline, PipelineConfig, RobotBlock, SensorBlock
from flexserve.reproduce import run_pipeline_on_tip_force
from flexserve.devices.rdt import RdtStatus
from flexserve.sim.sensor import SensorNoise
from flexserve.sim.tip_force_test import TipForceTest, relative_rms_error_pct, run_tip_force_test


@pytest.fixture(scope="module")
def noisy_run():
    return run_tip_force_test(TipForceTest(noise=SensorNoise(seed=3), duration_s=2.0))


def _errors(run, time_s, estimate):
    judged = time_s >= run.force_start_s + 0.2
    w = np.interp(time_s, run.time_s, run.tip_deflection_m[:, 0])[judged]
    f = np.interp(time_s, run.time_s, run.tip_force_N[:, 0])[judged]
    return (relative_rms_error_pct(estimate.tip_deflection_m[judged, 0], w),
            relative_rms_error_pct(estimate.tip_force_N[judged, 0], f))


def test_default_estimator_through_pipeline_meets_targets(noisy_run):
    """7812 Hz readings with bias and Axia80 noise → 500 Hz estimates within 1.5 % / 2 %."""
    time_s, estimates = run_pipeline_on_tip_force(noisy_run, PipelineConfig())
    assert np.median(np.diff(time_s)) == pytest.approx(1 / 500, rel=0.02)
    deflection, force = _errors(noisy_run, time_s, estimates["quasistatic"])
    assert deflection <= 1.5 and force <= 2.0
    assert np.all(np.abs(estimates["quasistatic"].tip_force_N[:, 1]) < 0.05)  # nothing in the other plane


def test_tare_removes_a_constant_offset():
    """A reading that looks like a 0.5 N tip load reads as 0.5 N until tared, then as zero."""
    from flexserve.model import ToolMount

    mount = ToolMount()
    f_s = mount.R_sensor_nozzle @ np.array([0.0, 0.5, 0.0])
    tip = mount.r_sensor_root_m + mount.R_sensor_nozzle @ np.array([0.015, 0.0, 0.0])
    offset = np.r_[f_s, np.cross(tip, f_s)]
    pipeline = EstimationPipeline(PipelineConfig())
    before = pipeline.process(*_static_blocks(160, offset))
    np.testing.assert_allclose(before.estimates["quasistatic"].tip_force_N[:, 0], 0.5, rtol=1e-9)
    pipeline.tare(*_static_blocks(160, offset))
    after = pipeline.process(*_static_blocks(160, offset))
    # the window open during the tare mixes samples from before it; from the next one on, zero
    np.testing.assert_allclose(after.estimates["quasistatic"].tip_force_N[1:], 0.0, atol=1e-12)


def test_kalman_as_primary_meets_targets_and_gives_a_tip_rate(noisy_run):
    time_s, estimates = run_pipeline_on_tip_force(noisy_run, PipelineConfig(estimators=("kalman", "quasistatic")))
    deflection, force = _errors(noisy_run, time_s, estimates["kalman"])
    assert deflection <= 1.5 and force <= 2.0
    assert estimates["kalman"].n_dof == 4 and np.abs(estimates["kalman"].qdot).max() > 0


def test_uio_beside_the_default_noise_free():
    run = run_tip_force_test(TipForceTest(noise=SensorNoise.noise_free(), duration_s=2.0))
    time_s, estimates = run_pipeline_on_tip_force(run, PipelineConfig(estimators=("quasistatic", "uio")))
    deflection, force = _errors(run, time_s, estimates["uio"])
    assert deflection <= 0.1 and force <= 2.0


def _static_blocks(n, wrench, status=0, stale=False):
    sensor = SensorBlock(np.arange(n) / 7812.0, np.tile(wrench, (n, 1)), np.full(n, status, np.uint32), is_saturated(np.full(n, status, np.uint32)))
    robot = RobotBlock.from_pose(np.tile([0.4, 0.0, 0.2, np.pi, 0, 0], (n, 1)), np.zeros((n, 6)), np.full(n, stale))
    return sensor, robot


def test_saturation_and_stale_robot_mark_estimates_invalid():
    out = EstimationPipeline(PipelineConfig()).process(*_static_blocks(160, np.zeros(6), status=int(RdtStatus.FT_OUT_OF_RANGE)))
    assert out.n_samples == 10 and not out.valid.any()
    assert set(out.invalid_reason) == {"sensor saturated"}
    out = EstimationPipeline(PipelineConfig()).process(*_static_blocks(160, np.zeros(6), stale=True))
    assert set(out.invalid_reason) == {"robot stream stale"}
    out = EstimationPipeline(PipelineConfig()).process(*_static_blocks(160, np.zeros(6)))
    assert out.valid.all() and not out.in_contact.any()


def test_non_finite_reading_is_flagged_not_propagated():
    pipeline = EstimationPipeline(PipelineConfig())
    sensor, robot = _static_blocks(160, np.zeros(6))
    sensor.wrench_sensor[3, 2] = np.nan
    out = pipeline.process(sensor, robot)
    assert out.invalid_reason[0] == "non-finite input" and out.valid[1:].all()
    assert np.all(np.isfinite(out.estimates["quasistatic"].q))


def test_holder_gravity_is_compensated_across_orientations():
    """A 50 g holder, tared pointing down, reads zero force when the tool is tilted by 30°."""
    config = PipelineConfig(holder_mass_kg=0.05, holder_com_sensor_m=(0.0, 0.0, 0.03))
    pipeline = EstimationPipeline(config)
    down, tilted = np.array([np.pi, 0, 0]), (Rotation.from_rotvec([0, 0.52, 0]) * Rotation.from_rotvec([np.pi, 0, 0])).as_rotvec()
    bias = np.array([0.3, -0.1, 0.2, 0.001, 0.002, -0.001])
    readings = []
    for rotvec in (down, tilted):
        pose = np.tile(np.r_[0.4, 0.0, 0.2, rotvec], (160, 1))
        readings.append(bias + pipeline._holder_wrench(Rotation.from_rotvec(pose[:, 3:]).as_quat()))
    n = 160
    robot_down = RobotBlock.from_pose(np.tile(np.r_[0.4, 0, 0.2, down], (n, 1)), np.zeros((n, 6)), np.zeros(n, bool))
    robot_tilted = RobotBlock.from_pose(np.tile(np.r_[0.4, 0, 0.2, tilted], (n, 1)), np.zeros((n, 6)), np.zeros(n, bool))
    pipeline.tare(SensorBlock(np.zeros(n), readings[0], np.zeros(n, np.uint32), np.zeros(n, bool)), robot_down)
    out = pipeline.process(SensorBlock(np.arange(n) / 7812, readings[1], np.zeros(n, np.uint32), np.zeros(n, bool)), robot_tilted)
    assert np.abs(out.estimates["quasistatic"].tip_force_N).max() < 1e-9
    assert abs(np.linalg.norm(readings[1][0, :3] - bias[:3]) - 0.05 * 9.80665) < 1e-9


@pytest.mark.parametrize("key, value", [("estimators", ()), ("estimators", ("lms",)), ("sensor_rate_hz", -1.0),
                                        ("estimation_rate_hz", 1e5), ("holder_mass_kg", -0.1),
                                        ("contact_velocity_time_s", 0.0)])
def test_config_errors_name_the_key(key, value):
    with pytest.raises(ValueError, match=key):
        PipelineConfig(**{key: value})


def test_shipped_config_matches_the_built_in_defaults():
    """web_config/flexserve.toml spells out the defaults; a typo there (a sign of a rotation) would be silent."""
    from flexserve.daemon.config import DaemonConfig, load_config

    shipped, built_in = load_config(), DaemonConfig()
    np.testing.assert_allclose(shipped.mount.R_tcp_nozzle, built_in.mount.R_tcp_nozzle, atol=1e-12)
    np.testing.assert_allclose(shipped.mount.r_tcp_nozzle_m, built_in.mount.r_tcp_nozzle_m, atol=1e-12)
    assert shipped.beam == built_in.beam and shipped.normal == built_in.normal
    assert shipped.estimation.holder_mass_kg == 0.2  # the simulated holder (flexserve.sim.plant.PlantConfig)


def test_a_smoother_and_the_quasi_static_estimate_come_out_aligned(noisy_run):
    """The Kalman smoother's estimates trail by its lag; the pipeline stamps every estimate with the time it
    describes, so both estimators agree on a slow load and the output has one time base."""
    time_s, estimates = run_pipeline_on_tip_force(noisy_run, PipelineConfig(estimators=("kalman", "quasistatic")))
    kalman, wls = estimates["kalman"], estimates["quasistatic"]
    assert kalman.n_samples == wls.n_samples == len(time_s)
    loaded = time_s > noisy_run.force_start_s + 0.2
    assert np.sqrt(np.mean((kalman.tip_force_N[loaded, 0] - wls.tip_force_N[loaded, 0]) ** 2)) < 0.01
    deflection, force = _errors(noisy_run, time_s, kalman)
    assert deflection <= 0.5 and force <= 0.5


def test_tare_measures_the_noise_and_the_weights_follow():
    """Readings with 4x the configured noise: the tare measures it per axis, the predicted force noise
    follows, and the health says so; a constant (frozen) window keeps the configured noise with a note."""
    rng = np.random.default_rng(2)
    n = 4000
    wrench = rng.standard_normal((n, 6)) * np.array([0.08] * 3 + [0.002] * 3)
    pipeline = EstimationPipeline(PipelineConfig())
    before = pipeline.predicted_force_noise_N()
    pipeline.tare(*_noisy_blocks(wrench))
    health = pipeline.health()
    np.testing.assert_allclose(health.measured_noise_std, [0.08] * 3 + [0.002] * 3, rtol=0.05)
    assert health.weights_noise.force_std_N == pytest.approx(0.08, rel=0.05)
    assert pipeline.predicted_force_noise_N() == pytest.approx(4 * before, rel=0.1)
    assert health.note == ""
    frozen = EstimationPipeline(PipelineConfig())
    frozen.tare(*_static_blocks(160, np.ones(6)))
    assert "did not vary" in frozen.health().note and frozen.noise == PipelineConfig().noise


def _noisy_blocks(wrench):
    n = len(wrench)
    sensor = SensorBlock(np.arange(n) / 7812.0, wrench, np.zeros(n, np.uint32), np.zeros(n, bool))
    return sensor, RobotBlock.from_pose(np.tile([0.4, 0.0, 0.2, np.pi, 0, 0], (n, 1)), np.zeros((n, 6)), np.zeros(n, bool))


@pytest.mark.parametrize("plant_length_m, mismatch", [(0.015, False), (0.030, True)])
def test_a_tool_that_does_not_match_its_configuration_is_reported(plant_length_m, mismatch):
    """The plant's nozzle twice as long as configured: the root moment per newton gives it away."""
    from flexserve.model import BeamParameters

    run = run_tip_force_test(TipForceTest(noise=SensorNoise(seed=5), duration_s=2.0,
                                          plant_params=BeamParameters(n_elements=10, length_m=plant_length_m)))
    n = run.time_s.shape[0]
    pipeline = EstimationPipeline(PipelineConfig())
    pose = np.tile([0.4, 0.1, 0.3, np.pi, 0.0, 0.0], (n, 1))
    sensor = SensorBlock(run.time_s, run.wrench_sensor, np.zeros(n, np.uint32), np.zeros(n, bool))
    robot = RobotBlock.from_pose(pose, np.zeros((n, 6)), np.zeros(n, bool))
    rest = run.rest
    pipeline.tare(SensorBlock(*(a[rest] for a in vars(sensor).values())), RobotBlock(*(a[rest] for a in vars(robot).values())))
    for start in range(0, n, 64):
        index = slice(start, start + 64)
        pipeline.process(SensorBlock(*(a[index] for a in vars(sensor).values())), RobotBlock(*(a[index] for a in vars(robot).values())))
    health = pipeline.health()
    assert health.measured_lever_arm_m == pytest.approx(plant_length_m, rel=0.05)
    assert health.configured_lever_arm_m == pytest.approx(0.015, rel=0.01)
    assert bool(health.note) == mismatch and (health.tool_residual_ratio > 10) == mismatch
    if mismatch:
        assert "30.0 mm" in health.note and "length_m = 15.0 mm" in health.note


def _sliding_tip_force_run(config, speed_noise_m_s=0.0):
    """The 1 N, 1 Hz tip-force run (noise-free plant readings) with the TCP sliding along x at 10 mm/s,
    its reported speed carrying white noise: the pipeline's output and the run."""
    run = run_tip_force_test(TipForceTest(noise=SensorNoise.noise_free(), duration_s=1.5))
    n = run.time_s.shape[0]
    pose = np.tile([0.4, 0.1, 0.3, np.pi, 0.0, 0.0], (n, 1))
    pose[:, 0] += 0.01 * run.time_s
    speed = np.zeros((n, 6))
    speed[:, 0] = 0.01
    speed[:, :3] += speed_noise_m_s * np.random.default_rng(5).standard_normal((n, 3))
    pipeline = EstimationPipeline(config)
    outputs = [pipeline.process(SensorBlock(run.time_s[s:s + 64], run.wrench_sensor[s:s + 64], np.zeros(len(run.time_s[s:s + 64]), np.uint32),
                                            np.zeros(len(run.time_s[s:s + 64]), bool)),
                                RobotBlock.from_pose(pose[s:s + 64], speed[s:s + 64], np.zeros(len(pose[s:s + 64]), bool)))
               for s in range(0, n, 64)]
    time_s = np.concatenate([o.time_s for o in outputs])
    velocity = np.concatenate([o.contact.velocity_mps for o in outputs])
    return run, time_s, velocity


def test_the_contact_velocity_is_the_rate_of_the_contact_point_with_the_deflection_rate():
    """Default: ṗ_c is the filtered rate of p_c (eq. 23 = d/dt eq. 21): the TCP's 10 mm/s plus the tip's
    deflection rate (the quasi-static estimate has none of its own), whatever noise the reported speed has."""
    run, time_s, velocity = _sliding_tip_force_run(PipelineConfig(), speed_noise_m_s=0.01)
    at_rest = (time_s > 0.01) & (time_s < run.force_start_s)
    np.testing.assert_allclose(velocity[at_rest], np.tile([0.01, 0.0, 0.0], (int(at_rest.sum()), 1)), atol=1e-6)
    judged = time_s > run.force_start_s + 0.2
    true_rate = np.gradient(run.tip_deflection_m[:, 0], run.time_s)
    lag_s = PipelineConfig().contact_velocity_time_s  # a first-order filter lags by about its time constant
    expected = np.interp(time_s[judged] - lag_s, run.time_s, true_rate)
    relative = velocity[judged] - [0.01, 0.0, 0.0]
    measured = relative[:, np.argmax(np.abs(relative).max(axis=0))]  # the tip's y deflection, along one world axis
    assert relative_rms_error_pct(np.abs(measured), np.abs(expected)) < 5.0


def test_the_papers_eq_24_with_the_reported_speed_is_a_switch():
    run, time_s, velocity = _sliding_tip_force_run(PipelineConfig(contact_velocity="reported"), speed_noise_m_s=0.0)
    np.testing.assert_allclose(velocity, np.tile([0.01, 0.0, 0.0], (len(time_s), 1)), atol=1e-12)  # no ė_r, no rotation
    with pytest.raises(ValueError, match="contact_velocity"):
        PipelineConfig(contact_velocity="pose")


def test_the_damping_correction_removes_the_force_lag_near_buckling():
    """At 0.8 of the buckling load the damped beam's root reaction trails the tip force by ~1 ms (a
    0.86 % force error at 1 Hz from the static inversion, with 2 or 4 elements alike); the quasi-static
    estimator's first-order correction takes it out."""
    from flexserve.model import BeamModel, BeamParameters
    from flexserve.reproduce import tip_force_experiment

    test = TipForceTest(axial_force_N=0.8 * BeamModel(BeamParameters(n_elements=10)).buckling_load_N(), duration_s=1.5)
    figures = {rate: tip_force_experiment(SensorNoise(seed=4), ("quasistatic",), test,
                                          PipelineConfig(max_compression_fraction=0.85, quasistatic_force_rate_time_s=rate)
                                          ).figures["quasistatic"] for rate in (None, PipelineConfig().quasistatic_force_rate_time_s)}
    static, corrected = figures.values()
    assert corrected.force_rms_pct <= 0.5 < static.force_rms_pct
    assert corrected.deflection_rms_pct <= static.deflection_rms_pct
