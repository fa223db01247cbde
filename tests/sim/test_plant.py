"""The plant against independent physics: statics of a pressed nozzle, friction while sliding, the
sensor reading as rigid-body transmission plus the holder's weight, status bits, seeds, clipping."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flexserve.estimation.surfaces import PlaneSurface
from flexserve.model import BeamParameters, ToolMount
from flexserve.sim.beam_plant import BeamPlant
from flexserve.sim.contact import ContactParameters
from flexserve.sim.plant import (
    FT_OUT_OF_RANGE_STATUS,
    GAGE_OUT_OF_RANGE_STATUS,
    Plant,
    PlantBlock,
    PlantConfig,
    status_bits,
)
from flexserve.sim.scenarios import (
    TOOL_DOWN_ROTVEC,
    SurfaceSlide,
    make_scenario,
    rigid_tip_offset_tcp_m,
    tabulated_membrane,
)
from flexserve.sim.sensor import SensorNoise

pytestmark = pytest.mark.unit

QUIET = PlantConfig(noise=SensorNoise.noise_free())


@dataclass(frozen=True)
class Press:
    """TCP held still with the undeflected tip at ``rigid_tip_m`` (below the surface), tool down."""

    surface: PlaneSurface
    rigid_tip_m: tuple[float, float, float]
    name: str = "press"
    mount: ToolMount = field(default_factory=ToolMount)

    def motion(self, time_s: np.ndarray):  # type: ignore[no-untyped-def]
        from flexserve.sim.scenarios import TcpMotion

        n = len(np.atleast_1d(time_s))
        offset = Rotation.from_rotvec(TOOL_DOWN_ROTVEC).apply(
            rigid_tip_offset_tcp_m(self.mount, BeamParameters(n_elements=10))
        )
        position = np.tile(np.asarray(self.rigid_tip_m) - offset, (n, 1))
        return TcpMotion(position, np.tile(TOOL_DOWN_ROTVEC, (n, 1)), np.zeros((n, 3)), np.zeros((n, 3)))

    def tip_force_nozzle_N(self, time_s: np.ndarray) -> None:
        return None


def run(plant: Plant, seconds: float, block: int = 64) -> PlantBlock:
    n = round(seconds * plant.config.sample_rate_hz)
    return PlantBlock.concatenate([plant.step(block) for _ in range(n // block)])


@pytest.fixture(scope="module")
def static_press() -> tuple[Plant, PlantBlock]:
    tilted = PlaneSurface.tilted(20.0, level_direction=(0.0, 1.0, 0.0), point_m=(0.45, 0.0, 0.0))
    depth = 3e-4
    # a larger slip speed makes the regularised friction creep to rest quickly (tau = mu f_n / (v_s k_beam))
    config = replace(QUIET, contact=ContactParameters(slip_speed_m_s=0.02))
    plant = Plant(Press(tilted, (0.45, 0.0, -depth)), config)
    return plant, run(plant, 0.4)


def test_static_press_is_penalty_contact_and_beam_statics(static_press) -> None:  # type: ignore[no-untyped-def]
    plant, block = static_press
    last = -1
    normal = block.normal_world[last]
    force = block.tip_force_world_N[last]
    f_n = force @ normal
    assert block.in_contact[last]
    assert f_n == pytest.approx(plant.config.contact.stiffness_N_m * block.penetration_m[last], rel=1e-4)
    assert np.linalg.norm(force - f_n * normal) < 2e-3 * f_n  # friction has crept away at rest
    # normal/transverse split: the tool is vertical, the normal is 20 deg off it
    axial, f_y, f_z = block.tip_force_nozzle_N[last]
    p = -axial
    assert p == pytest.approx(f_n * np.cos(np.radians(20.0)), rel=2e-3)
    assert np.hypot(f_y, f_z) == pytest.approx(f_n * np.sin(np.radians(20.0)), rel=5e-3)
    # the beam sits at its static deflection for that tip load and axial force (eq. 14 with K(p));
    # the plant's discretisation uses p rounded to axial_resolution_N
    model, resolution = plant.model, plant.config.axial_resolution_N
    p_binned = round(p / resolution) * resolution
    np.testing.assert_allclose(block.q[last, 0], model.static_deflection(f_y, p_binned), rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(block.q[last, 1], model.static_deflection(f_z, p_binned), rtol=1e-6, atol=1e-12)
    assert np.linalg.norm(block.q[last, 0] - model.static_deflection(f_y, p)) < 2e-3 * np.linalg.norm(block.q[last, 0])
    # the tip is where the penetration says, relative to the surface
    tip = block.tip_world_m[last]
    assert plant.scenario.surface.height_above(tip[None])[0] == pytest.approx(
        -block.penetration_m[last] / normal[2], rel=1e-3
    )


def test_static_reading_is_rigid_body_transmission_plus_weight(static_press) -> None:  # type: ignore[no-untyped-def]
    plant, block = static_press
    cfg, mount, i = plant.config, plant.config.mount, -1
    rotation_world_sensor = Rotation.from_rotvec(block.tcp_rotvec[i]).as_matrix() @ mount.R_tcp_sensor
    force_sensor = rotation_world_sensor.T @ block.tip_force_world_N[i]  # the tool pushes the sensor with it
    e_r = plant.model.tip_position(block.q[i, 0], block.q[i, 1])
    tip_sensor = mount.r_sensor_root_m + mount.R_sensor_nozzle @ e_r
    weight = rotation_world_sensor.T @ (cfg.holder_mass_kg * np.asarray(cfg.gravity_world_m_s2))
    expected = np.concatenate(
        [force_sensor + weight, np.cross(tip_sensor, force_sensor) + np.cross(cfg.holder_com_sensor_m, weight)]
    )
    np.testing.assert_allclose(block.wrench_true_sensor[i], expected, atol=2e-5)
    np.testing.assert_array_equal(block.wrench_sensor, block.wrench_true_sensor)  # noise-free sensor


def test_plant_beam_is_the_beam_plant(static_press) -> None:  # type: ignore[no-untyped-def]
    plant, block = static_press
    beam = BeamPlant(plant.config.beam, plant.config.sample_rate_hz, p_resolution_N=plant.config.axial_resolution_N)
    p = -block.tip_force_nozzle_N[:, 0]
    # the axial force is held over each solved block at the value of the block's previous sample
    chunk = plant.config.max_block_samples
    held = np.repeat(np.concatenate([[0.0], p[chunk - 1 :: chunk]])[: -(-len(p) // chunk)], chunk)[: len(p)]
    reference = beam.step_block(block.tip_force_nozzle_N[:, 1:], held)
    np.testing.assert_allclose(block.q, reference.q, rtol=1e-9, atol=1e-15)
    # the two sum their blocks in different orders, and BLAS kernels differ between CPUs (an AMD EPYC's
    # differed by 1.2e-9 relative on one small entry): agreement to 1e-9 of the largest reaction
    scale = float(np.abs(reference.root_reaction).max())
    np.testing.assert_allclose(block.root_reaction, reference.root_reaction, rtol=1e-9, atol=1e-9 * scale)


def test_sliding_friction_is_mu_fn_against_the_motion() -> None:
    plant = Plant("plane", QUIET)
    _, dwell, _, _, _ = plant.scenario.phase_ends_s
    block = run(plant, dwell + 1.0)
    sliding = block.time_s > dwell + 0.4
    normal, force = block.normal_world[sliding], block.tip_force_world_N[sliding]
    f_n = np.sum(force * normal, axis=1)
    f_t = force - f_n[:, None] * normal
    assert np.all(block.in_contact[sliding])
    assert np.all(np.abs(f_n - 2.0) < 0.3)  # the scripted height presses ~2 N
    slip = plant.config.contact.slip_speed_m_s
    np.testing.assert_allclose(np.linalg.norm(f_t, axis=1), 0.3 * f_n * np.tanh(0.012 / slip), rtol=1e-3)  # tanh(12 mm/s / v_s)
    direction = (
        block.tcp_velocity_m_s[sliding] - np.sum(block.tcp_velocity_m_s[sliding] * normal, axis=1)[:, None] * normal
    )
    cosine = np.sum(f_t * direction, axis=1) / np.linalg.norm(f_t, axis=1) / np.linalg.norm(direction, axis=1)
    assert np.all(cosine < -0.999)


def test_membrane_slide_keeps_the_contact_force_between_1_and_3_N_inside_the_friction_cone() -> None:
    membrane = tabulated_membrane()
    slide = SurfaceSlide(
        "membrane-fast", membrane, (0.395, -0.025), (0.505, -0.025), speed_m_s=0.04, approach_s=0.3, dwell_s=0.1
    )
    plant = Plant(slide, QUIET)
    _, dwell, end, _, _ = slide.phase_ends_s
    block = run(plant, end, block=32)
    sliding = block.time_s > dwell + 0.1
    f_n = np.sum(block.tip_force_world_N[sliding] * block.normal_world[sliding], axis=1)
    assert np.all(block.in_contact[sliding])
    assert 1.0 < f_n.min() and f_n.max() < 3.0
    assert plant.axial_clip_count == 0
    assert block.tip_world_m[sliding, 2].max() > 0.017  # it went over the peak
    # Coulomb: the tangential force never exceeds mu f_n, over the creases and the stick-slip onset
    # (the reported force is the solve's last iterate: consistent with the state within its tolerance)
    touching = block.in_contact
    normal, force = block.normal_world[touching], block.tip_force_world_N[touching]
    along = np.sum(force * normal, axis=1)
    tangential = np.linalg.norm(force - along[:, None] * normal, axis=1)
    cone = plant.config.contact.friction_coefficient * along + plant.config.contact_tolerance_N
    assert np.all(tangential <= cone)
    assert plant.unconverged_blocks == 0


@pytest.mark.parametrize("name", ["plane", "membrane"])
def test_contact_solve_converges_within_its_budget_at_the_stick_slip_onset(name: str) -> None:
    """The slides start from rest on the surface: the tip sticks, the nozzle bends, the tip slips.
    Every block of that transition converges (no sample left unconverged) and no block needs more
    than its evaluation budget, so its cost is bounded."""
    plant = Plant(name, QUIET)
    _, dwell, _, _, _ = plant.scenario.phase_ends_s
    while plant.time_s < dwell - 0.05:
        plant.step(32)
    evaluations = []
    while plant.time_s < dwell + 0.3:
        before = plant.contact_evaluations
        block = plant.step(32)
        evaluations.append(plant.contact_evaluations - before)
        assert block.in_contact.all()
    assert plant.unconverged_blocks == 0
    assert max(evaluations) <= plant.config.max_contact_evaluations
    # it did slip: the tip moves with the TCP at the end and friction is mu f_n
    f_n = np.sum(block.tip_force_world_N * block.normal_world, axis=1)
    tangential = np.linalg.norm(block.tip_force_world_N - f_n[:, None] * block.normal_world, axis=1)
    slip = plant.config.contact.slip_speed_m_s
    np.testing.assert_allclose(tangential, 0.3 * f_n * np.tanh(0.012 / slip), rtol=2e-2)


def test_lifted_free_response_is_the_beam_stepped_sample_by_sample() -> None:
    """X_free from the stacked powers of Phi = the BeamPlant's FOH step with zero new force."""
    plant = Plant("free", QUIET)
    rng = np.random.default_rng(1)
    x, u = rng.normal(size=plant.beam.x.shape) * 1e-4, rng.normal(size=2)
    lifted = plant._lifted()
    free = lifted.free_response(x, u, 20)
    beam = BeamPlant(plant.config.beam, plant.config.sample_rate_hz, p_resolution_N=plant.config.axial_resolution_N)
    beam.x, beam.u = x.copy(), u.copy()
    reference = beam.step_block(np.zeros((20, 2)), 0.0)
    np.testing.assert_allclose(free[:, :, : plant.model.n_dof].transpose(1, 0, 2), reference.q, rtol=1e-9, atol=1e-18)


def test_free_motion_reads_the_holder_weight_plus_bias_and_noise() -> None:
    noise = SensorNoise(seed=4)
    plant = Plant("free", replace(QUIET, noise=noise))
    block = run(plant, 0.5)
    assert not block.in_contact.any()
    np.testing.assert_array_equal(block.tip_force_world_N, 0.0)
    cfg = plant.config
    rotation_world_sensor = Rotation.from_rotvec(block.tcp_rotvec).as_matrix() @ cfg.mount.R_tcp_sensor
    weight = np.einsum("nji,j->ni", rotation_world_sensor, cfg.holder_mass_kg * np.asarray(cfg.gravity_world_m_s2))
    expected = np.concatenate([weight, np.cross(cfg.holder_com_sensor_m, weight)], axis=1)
    np.testing.assert_allclose(block.wrench_true_sensor, expected, atol=1e-12)
    residual = block.wrench_sensor - expected - np.asarray(noise.bias)
    sigma = np.array([noise.force_sigma_N] * 3 + [noise.torque_sigma_Nm] * 3)
    np.testing.assert_allclose(residual.std(axis=0), sigma, rtol=0.06)
    assert np.all(np.abs(residual.mean(axis=0)) < 4 * sigma / np.sqrt(len(block)))
    assert np.ptp(weight[:, 1]) > 0.2  # the weight really turned in the sensor frame (0.11 rad of tilt)


def test_seed_determinism() -> None:
    def readings(seed: int) -> np.ndarray:
        plant = Plant("sinusoid", replace(QUIET, noise=SensorNoise(seed=seed)))
        return run(plant, 0.1, block=50).wrench_sensor

    np.testing.assert_array_equal(readings(7), readings(7))
    assert not np.array_equal(readings(7), readings(8))


def test_status_bits_follow_the_105_percent_rule() -> None:
    config = PlantConfig()
    wrenches = np.array(
        [
            [300.0, 0.0, 0.0, 0.0, 0.0, 8.0],  # 60 % + 40 % = 100 %: fine
            [300.0, 0.0, 0.0, 0.0, 0.0, 10.0],  # 60 % + 50 % = 110 %
            [0.0, 0.0, 450.0, 12.0, 0.0, 0.0],  # Fz 50 % + Txy 60 %
            [0.0, 0.0, 0.0, 0.0, 35.0, 0.0],  # 175 % on one axis: gage saturation too
        ]
    )
    status = status_bits(wrenches, config)
    assert status[0] == 0
    assert status[1] == FT_OUT_OF_RANGE_STATUS == 0xC0000000
    assert status[2] == FT_OUT_OF_RANGE_STATUS
    assert status[3] == FT_OUT_OF_RANGE_STATUS | GAGE_OUT_OF_RANGE_STATUS


def test_saturation_sets_the_status_bit_in_the_plant() -> None:
    # a tiny calibrated range: the 1 N sinusoid's root torque (~0.09 N m) overloads Txy at its peaks
    small = replace(QUIET, holder_mass_kg=0.0, ft_range=(5.0, 5.0, 5.0, 0.06, 0.06, 0.06))
    plant = Plant("sinusoid", small)
    block = run(plant, 1.0, block=128)
    w = block.wrench_true_sensor
    use = np.maximum(
        np.hypot(w[:, 0], w[:, 1]) / 5 + np.abs(w[:, 5]) / 0.06, np.abs(w[:, 2]) / 5 + np.hypot(w[:, 3], w[:, 4]) / 0.06
    )
    over = use > 1.05
    assert 0 < over.sum() < len(block)
    np.testing.assert_array_equal(block.status & np.uint32(FT_OUT_OF_RANGE_STATUS) != 0, over)


def test_axial_force_is_clipped_below_buckling_and_flagged() -> None:
    plant = Plant(Press(PlaneSurface(), (0.45, 0.0, -2e-3)), QUIET)  # 2 mm deep: 40 N > 0.8 * 23 N
    block = run(plant, 0.05)
    limit = 0.8 * plant.model.buckling_load_N()
    p = -block.tip_force_nozzle_N[:, 0]
    assert block.axial_clipped.any() and plant.axial_clip_count == block.axial_clipped.sum()
    np.testing.assert_allclose(p[block.axial_clipped], limit)
    assert np.all(p <= limit + 1e-12)


def test_registry_scenarios_run_and_bad_config_names_the_field() -> None:
    for name in ("membrane", "twist"):
        assert len(Plant(name, QUIET).step(8)) == 8
    with pytest.raises(ValueError, match="max_axial_fraction"):
        PlantConfig(max_axial_fraction=1.5)
    with pytest.raises(ValueError, match="max_contact_evaluations"):
        PlantConfig(max_contact_evaluations=1)
    with pytest.raises(ValueError, match="contact_tolerance_N"):
        PlantConfig(contact_tolerance_N=0.0)
    with pytest.raises(ValueError, match="Plant.step"):
        Plant(make_scenario("free"), QUIET).step(0)


def test_a_copied_or_pickled_running_plant_continues_as_the_original() -> None:
    """The rig pickles its plant into the plant process and the closed loop deep-copies a settled
    one: the copy's cached block solvers must be its own, not views of the original's."""
    import copy
    import pickle

    plant = Plant("membrane", QUIET)
    while plant.time_s < plant.scenario.phase_ends_s[1] + 0.05:  # sliding, with solver caches in use
        plant.step(32)
    copies = [copy.deepcopy(plant), pickle.loads(pickle.dumps(plant))]
    reference = run(plant, 0.02, block=32)
    for twin in copies:
        np.testing.assert_array_equal(run(twin, 0.02, block=32).wrench_sensor, reference.wrench_sensor)
