"""The paper's unknown input observer against an N = 10 plant, Theorem 1, and the algebra of Prop. 1."""

import math

import numpy as np
import pytest
import scipy.linalg

from flexserve.estimation.result import DeflectionEstimate
from flexserve.estimation.uio import (
    DETECTABILITY_CONDITION,
    RANK_CONDITION,
    PlaneEstimate,
    UIOConfig,
    UIOExistenceError,
    UnknownInputObserver,
    check_existence,
    design_uio,
    extended_model,
    zero_order_hold,
)
from flexserve.model import BeamModel, BeamParameters, ToolMount
from flexserve.sim.beam_plant import BeamPlant
from flexserve.sim.sensor import ForceTorqueSensor, SensorNoise

pytestmark = pytest.mark.unit

RATE_HZ = 7000.0  # the paper's Fig. 6 rate
DURATION_S = 3.0
JUDGED_FROM_S = 0.2
Z_PLANE_SCALE = -0.6  # the z-plane force is -0.6 × the y-plane one, so the planes are told apart
VARIANTS = ["discrete", "continuous"]


def rms_error_pct(estimate: np.ndarray, truth: np.ndarray, judged: np.ndarray) -> float:
    return float(100.0 * np.sqrt(np.mean((estimate[judged] - truth[judged]) ** 2) / np.mean(truth[judged] ** 2)))


def plant_run(rate_hz: float, duration_s: float, p_N: np.ndarray | float = 0.0):
    """N = 10 plant from rest under a 1 N, 1 Hz tip force (Fig. 6): (time, applied forces (n, 2), plant output)."""
    t = np.arange(round(duration_s * rate_hz)) / rate_hz
    force = np.sin(2.0 * np.pi * t)[:, None] * np.array([1.0, Z_PLANE_SCALE])
    plant = BeamPlant(BeamParameters(n_elements=10), sample_rate_hz=rate_hz)
    return t, force, plant.step_block(force, np.broadcast_to(p_N, t.shape))


def errors_pct(estimate: DeflectionEstimate, force: np.ndarray, truth, t: np.ndarray) -> np.ndarray:
    """(plane, [deflection, force]) RMS errors in % of the truth's RMS, judged for t >= 0.2 s."""
    judged = t >= JUDGED_FROM_S
    return np.array(
        [
            [
                rms_error_pct(estimate.tip_deflection_m[:, k], truth.tip_deflection_m[:, k], judged),
                rms_error_pct(estimate.tip_force_N[:, k], force[:, k], judged),
            ]
            for k in range(2)
        ]
    )


@pytest.fixture(scope="module")
def fig6():
    return plant_run(RATE_HZ, DURATION_S)


@pytest.fixture(scope="module")
def beam1() -> BeamModel:
    return BeamModel(BeamParameters(n_elements=1))


@pytest.mark.parametrize("discretisation", VARIANTS)
def test_fig6_noise_free_n10_plant(fig6, discretisation):
    """Paper Fig. 6: the N = 1 observer on an N = 10 plant, 7 kHz, 1 N 1 Hz: w(L) within 0.1 %, force within 2 %."""
    t, force, truth = fig6
    observer = UnknownInputObserver(UIOConfig(sample_rate_hz=RATE_HZ, discretisation=discretisation))
    estimate = observer.update(truth.root_reaction, truth.axial_force_N)
    assert isinstance(estimate, DeflectionEstimate)
    errors = errors_pct(estimate, force, truth, t)
    print(f"\nUIO {discretisation}, noise-free, 7 kHz: [w %, F %] per plane [y, z] = {np.round(errors, 4).tolist()}")
    assert np.all(errors[:, 0] <= 0.1)
    assert np.all(errors[:, 1] <= 2.0)
    # the estimated state reproduces the plant's tip slope too (beyond what the requirement asks)
    judged = t >= JUDGED_FROM_S
    assert rms_error_pct(estimate.q[:, 0, -1], truth.q[:, 0, -1], judged) <= 0.5


def test_axia80_noise_ruins_the_uio(fig6):
    """The finding: Axia80-class noise (0.02 N, 0.0005 N m per sample, through the mount) swamps the estimate."""
    t, force, truth = fig6
    mount = ToolMount()
    force_s, torque_s = mount.root_to_wrench(truth.root_reaction, truth.axial_force_N)
    figures = {}
    for name, noise in {
        "axia80": SensorNoise(bias=(0.0,) * 6, seed=3),
        "m20 datasheet": SensorNoise(force_sigma_N=0.125, torque_sigma_Nm=0.0075, bias=(0.0,) * 6, seed=3),
    }.items():
        reading = ForceTorqueSensor(noise).read(np.hstack([force_s, torque_s]), t)
        q_m, p = mount.wrench_to_root(reading[:, :3], reading[:, 3:])
        observer = UnknownInputObserver(UIOConfig(sample_rate_hz=RATE_HZ))
        figures[name] = errors_pct(observer.update(q_m, p), force, truth, t)
        print(
            f"\nUIO discrete, {name} noise, 7 kHz: [w %, F %] per plane [y, z] = {np.round(figures[name], 1).tolist()}"
        )
    clean = errors_pct(
        UnknownInputObserver(UIOConfig(sample_rate_hz=RATE_HZ)).update(truth.root_reaction, truth.axial_force_N),
        force,
        truth,
        t,
    )
    assert np.all(figures["axia80"] > 20.0 * clean)
    assert np.all(figures["axia80"][:, 0] > 5.0)  # deflection error of several % at least
    assert np.all(figures["m20 datasheet"] > figures["axia80"])


@pytest.mark.parametrize("discretisation", VARIANTS)
@pytest.mark.parametrize("outputs", [("force",), ("torque",)])
def test_single_root_channel_has_no_uio(beam1, outputs, discretisation):
    """Root force only or root torque only: non-minimum-phase invariant zeros make (C, A1) undetectable."""
    config = UIOConfig(sample_rate_hz=RATE_HZ, outputs=outputs, discretisation=discretisation)
    with pytest.raises(UIOExistenceError, match=r"\(C, A1\) detectable") as failure:
        design_uio(beam1, config)
    assert failure.value.condition == DETECTABILITY_CONDITION
    # independent: the invariant zeros of the square system (A, E, c) from the Rosenbrock pencil
    a, e, c = extended_model(beam1, 0.0, config)
    if discretisation == "discrete":
        a, e = zero_order_hold(a, e, config.sample_period_s)
    n = a.shape[0]
    pencil = np.block([[a, e], [c, np.zeros((1, 1))]])
    mass = np.zeros((n + 1, n + 1))
    mass[:n, :n] = np.eye(n)
    zeros = scipy.linalg.eigvals(pencil, mass)
    zeros = zeros[np.isfinite(zeros)]
    unstable = zeros[np.abs(zeros) >= 1] if discretisation == "discrete" else zeros[zeros.real >= 0]
    assert len(unstable) == 2  # a pair of real zeros per channel for N = 1
    np.testing.assert_allclose(np.sort(failure.value.modes.real), np.sort(unstable.real), rtol=1e-4)


def test_rank_condition_fails_without_the_filtered_force_state(beam1):
    """Without the paper's extension, CE = 0 (mass-proportional damping): rank(CE) = 0 < rank(E) = 1."""
    a, b, c, _ = beam1.state_space(0.0)
    with pytest.raises(UIOExistenceError, match=r"rank\(CE\) = rank\(E\)") as failure:
        check_existence(a, b, c, discrete=False)
    assert failure.value.condition == RANK_CONDITION


@pytest.mark.parametrize("discretisation", VARIANTS)
def test_uio_exists_with_both_channels_and_satisfies_prop1(beam1, discretisation):
    """N = 1, force + torque: the design exists; (I - HC)E = 0, F stable, K2 = F H, K = K1 + K2 (eq. 20)."""
    config = UIOConfig(sample_rate_hz=RATE_HZ, discretisation=discretisation)
    design = design_uio(beam1, config)
    n = design.a.shape[0]
    assert design.a.shape == (5, 5) and design.c.shape == (2, 5)
    np.testing.assert_allclose(design.t, np.eye(n) - design.h @ design.c, atol=1e-15)
    assert np.abs((np.eye(n) - design.h @ design.c) @ design.e).max() <= 1e-12 * np.abs(design.e).max()
    np.testing.assert_allclose(design.a1, design.t @ design.a, rtol=1e-12, atol=1e-12 * np.abs(design.a1).max())
    np.testing.assert_allclose(
        design.f, design.a1 - design.k1 @ design.c, rtol=1e-9, atol=1e-9 * np.abs(design.f).max()
    )
    np.testing.assert_allclose(design.k, design.k1 + design.f @ design.h, rtol=1e-12)
    eigenvalues = np.linalg.eigvals(design.f)
    if discretisation == "discrete":
        assert np.abs(eigenvalues).max() < 1.0  # Schur
    else:
        assert eigenvalues.real.max() < 0.0  # Hurwitz
    assert design.spectral_radius < 1.0


@pytest.mark.parametrize("discretisation", VARIANTS)
@pytest.mark.parametrize("p_N", [0.0, 0.35, -0.5])
def test_capped_placement_gives_python_controls_gains(beam1, discretisation, p_N):
    """PLACEMENT_SWEEPS Tits–Yang sweeps give the gains of python-control's ``place`` (its 30 sweeps)
    to well within the spread of the design grid, and the same closed-loop poles."""
    import warnings

    import control

    config = UIOConfig(sample_rate_hz=RATE_HZ, discretisation=discretisation)
    design = design_uio(beam1, config, p_N)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reference = np.asarray(control.place(design.a1.T, design.c.T, np.linalg.eigvals(design.f))).T
    np.testing.assert_allclose(design.k1, reference, rtol=0, atol=1e-3 * np.abs(reference).max())
    f_reference = design.a1 - reference @ design.c
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(design.f)), np.sort_complex(np.linalg.eigvals(f_reference)),
                               rtol=0, atol=1e-6 * max(1.0, np.abs(np.linalg.eigvals(f_reference)).max()))


def test_error_obeys_e_next_equals_F_e_for_any_unknown_input(beam1):
    """On its own sampled model the observer error evolves as e⁺ = F e whatever the tip force does."""
    config = UIOConfig(sample_rate_hz=RATE_HZ)
    observer = UnknownInputObserver(config, BeamParameters(n_elements=1))
    design = observer.design(0.0)
    rng = np.random.default_rng(7)
    n = 400
    d = rng.normal(scale=2.0, size=n)  # a wild unknown input, far from a smooth force
    x = np.concatenate([beam1.static_deflection(0.8), np.zeros(beam1.n_dof), [0.8]])
    states, outputs = np.empty((n, 5)), np.empty((n, 2))
    for k in range(n):
        states[k], outputs[k] = x, design.c @ x
        x = design.a @ x + design.e[:, 0] * d[k]
    estimate = observer.update(outputs, np.zeros(n))
    assert isinstance(estimate, PlaneEstimate)
    x_hat = np.column_stack([estimate.q, estimate.qdot, estimate.tip_force_N])
    error = states[0] - x_hat[0]
    scale = np.abs(states).max(axis=0)
    for k in range(n):
        assert np.all(np.abs(states[k] - x_hat[k] - error) <= 1e-6 * scale)
        error = design.f @ error
    assert np.abs(states[-1] - x_hat[-1]).max() <= 1e-6 * scale.max()


def test_lifted_blocks_equal_the_per_sample_recursion(fig6):
    """Eq. (18) run sample by sample equals the lifted block product, however the blocks are cut."""
    _, _, truth = fig6
    n = 3000
    q_m, p = truth.root_reaction[:n], truth.axial_force_N[:n]
    observer = UnknownInputObserver(UIOConfig(sample_rate_hz=RATE_HZ))
    design = observer.design(0.0)
    z = np.zeros((5, 2))
    reference = np.empty((n, 5, 2))
    for k in range(n):
        y = q_m[k].T  # (component, plane)
        reference[k] = z + design.h @ y
        z = design.transition @ z + design.input_matrix @ y
    whole = observer.update(q_m, p)
    observer.reset()
    cuts = np.sort(np.random.default_rng(1).choice(np.arange(1, n), size=60, replace=False))
    pieces = [observer.update(q, pp) for q, pp in zip(np.split(q_m, cuts), np.split(p, cuts))]
    pieces = DeflectionEstimate.concatenate(pieces)
    scale = np.abs(reference).max(axis=0)
    for estimate in (whole, pieces):
        assert np.all(np.abs(estimate.q - np.moveaxis(reference[:, :2], 2, 1)) <= 1e-9 * np.moveaxis(scale[:2], 1, 0))
        assert np.all(np.abs(estimate.tip_force_N - reference[:, -1]) <= 1e-9 * scale[-1])


def test_one_plane_input_equals_that_plane_of_two(fig6):
    _, _, truth = fig6
    q_m = truth.root_reaction[:2000]
    both = UnknownInputObserver(UIOConfig(sample_rate_hz=RATE_HZ)).update(q_m, np.zeros(2000))
    single = UnknownInputObserver(UIOConfig(sample_rate_hz=RATE_HZ)).update(q_m[:, 1], np.zeros(2000))
    np.testing.assert_allclose(
        single.tip_deflection_m, both.tip_deflection_m[:, 1], rtol=0, atol=1e-10 * np.abs(both.tip_deflection_m).max()
    )
    np.testing.assert_allclose(
        single.tip_force_N, both.tip_force_N[:, 1], rtol=0, atol=1e-10 * np.abs(both.tip_force_N).max()
    )


def test_scheduling_on_the_axial_force():
    """Plant under p = 2 N: the design at the measured p tracks; the p = 0 design is far off (K(p), K_m(p))."""
    t, force, truth = plant_run(RATE_HZ, 1.0, p_N=2.0)
    config = UIOConfig(sample_rate_hz=RATE_HZ)
    scheduled = errors_pct(
        UnknownInputObserver(config).update(truth.root_reaction, truth.axial_force_N), force, truth, t
    )
    ignored = errors_pct(UnknownInputObserver(config).update(truth.root_reaction, np.zeros_like(t)), force, truth, t)
    assert np.all(scheduled[:, 0] <= 0.1) and np.all(scheduled[:, 1] <= 2.0)
    assert np.all(ignored[:, 0] > 10.0)


def test_design_change_carries_the_estimate_over():
    """p steps from 0 to 2 N mid-run: after the switch the new design tracks without a restart transient."""
    rate = RATE_HZ
    t = np.arange(int(1.0 * rate)) / rate
    p = np.where(t < 0.5, 0.0, 2.0)
    force = np.sin(2.0 * np.pi * t)[:, None] * np.array([1.0, Z_PLANE_SCALE])
    truth = BeamPlant(sample_rate_hz=rate).step_block(force, p)
    observer = UnknownInputObserver(UIOConfig(sample_rate_hz=rate))
    # blocks of 14 samples (500 Hz) so the switch happens inside the run, not at a reset
    estimate = DeflectionEstimate.concatenate(
        [
            observer.update(q, pp)
            for q, pp in zip(np.split(truth.root_reaction, range(14, t.size, 14)), np.split(p, range(14, t.size, 14)))
        ]
    )
    after = (t >= 0.5) & (t < 0.52)  # the first 20 ms after the switch
    deflection_error = np.abs(estimate.tip_deflection_m[after] - truth.tip_deflection_m[after]).max()
    assert deflection_error <= 0.01 * np.abs(truth.tip_deflection_m).max()
    assert observer.cached_designs_p_N == (0.0, 2.0)


def test_axial_force_beyond_the_grid_is_clipped_and_counted():
    observer = UnknownInputObserver(UIOConfig(sample_rate_hz=RATE_HZ, p_max_N=1.0))
    observer.update(np.zeros((10, 2, 2)), np.array([0.0] * 7 + [1.5, -3.0, 1.0]))
    assert observer.p_clipped_samples == 2
    assert observer.design(5.0).p_N == pytest.approx(1.0)


def test_update_rejects_bad_blocks():
    observer = UnknownInputObserver(UIOConfig(sample_rate_hz=RATE_HZ))
    with pytest.raises(ValueError, match="root_reaction shape"):
        observer.update(np.zeros((5, 3)), np.zeros(5))
    with pytest.raises(ValueError, match="axial_force_N shape"):
        observer.update(np.zeros((5, 2, 2)), np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        observer.update(np.full((5, 2, 2), np.nan), np.zeros(5))
    observer.update(np.zeros((5, 2, 2)), np.zeros(5))
    with pytest.raises(ValueError, match="reset"):
        observer.update(np.zeros((5, 2)), np.zeros(5))
    observer.reset()
    assert isinstance(observer.update(np.zeros((5, 2)), np.zeros(5)), PlaneEstimate)


@pytest.mark.parametrize(
    "field, value",
    [
        ("n_elements", 0),
        ("sample_rate_hz", -1.0),
        ("outputs", ("force", "moment")),
        ("outputs", ()),
        ("filter_bandwidth_rad_s", math.nan),
        ("poles", "lqr"),
        ("pole_hz", 0.0),
        ("discretisation", "tustin"),
        ("p_grid_step_N", 0.0),
        ("p_max_N", -1.0),
        ("lifted_block_samples", 2.5),
    ],
)
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"UIOConfig.{field}"):
        UIOConfig(**{field: value})


def test_grid_must_stay_below_buckling():
    with pytest.raises(ValueError, match="UIOConfig.p_max_N"):
        UnknownInputObserver(UIOConfig(p_max_N=30.0))
