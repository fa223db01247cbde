"""The fine test-plant beam: exact statics at steady state and its first natural frequency."""

from __future__ import annotations

import numpy as np
import pytest

from flexserve.model import BeamParameters
from flexserve.sim.beam_plant import BeamPlant

pytestmark = pytest.mark.unit

RATE_HZ = 7812.0


def test_steady_state_is_the_cantilever_deflection_and_reaction() -> None:
    params = BeamParameters(n_elements=10)
    plant = BeamPlant(params, RATE_HZ)
    force = 0.7
    n = int(0.9 * RATE_HZ)  # 20 time constants 1 / (zeta omega_1)
    out = plant.step_block(np.tile([force, -0.3], (n, 1)), np.zeros(n))
    length, ei = params.length_m, params.bending_stiffness_Nm2
    np.testing.assert_allclose(out.tip_deflection_m[-1], np.array([force, -0.3]) * length**3 / (3 * ei), rtol=1e-6)
    # clamp on beam at rest: R_w = -F, R_theta = -F L (docs/model.md §4 acceptance case)
    np.testing.assert_allclose(out.root_reaction[-1, 0], [-force, -force * length], rtol=1e-6)
    np.testing.assert_allclose(out.qdot[-1], 0.0, atol=1e-7)  # vs ~0.2 m/s of the released ringing


def test_steady_state_under_axial_compression_is_softer() -> None:
    plant = BeamPlant(BeamParameters(n_elements=10), RATE_HZ)
    p = 5.0
    n = int(0.8 * RATE_HZ)
    out = plant.step_block(np.tile([0.5, 0.0], (n, 1)), np.full(n, p))
    np.testing.assert_allclose(out.q[-1, 0], plant.model.static_deflection(0.5, p), rtol=1e-6)
    assert out.tip_deflection_m[-1, 0] > 1.2 * 0.5 * plant.model.tip_compliance(0.0)  # p/P_cr ~ 0.22


def test_free_response_after_release_rings_at_the_first_eigenfrequency() -> None:
    params = BeamParameters(n_elements=10)
    plant = BeamPlant(params, RATE_HZ)
    n = plant.model.n_dof
    plant.x[0, :n] = plant.model.static_deflection(1.0)  # held deflected, then released
    out = plant.step_block(np.zeros((int(0.25 * RATE_HZ), 2)), np.zeros(int(0.25 * RATE_HZ)))
    w = out.tip_deflection_m[:, 0]
    t = np.arange(1, len(w) + 1) / RATE_HZ
    crossings = np.flatnonzero(np.sign(w[1:]) != np.sign(w[:-1]))
    exact = t[crossings] - w[crossings] * (t[crossings + 1] - t[crossings]) / (w[crossings + 1] - w[crossings])
    period = 2 * np.mean(np.diff(exact))
    f1 = plant.model.eigenfrequencies_hz()[0]
    zeta = params.damping_zeta1
    assert 1.0 / period == pytest.approx(f1 * np.sqrt(1 - zeta**2), rel=2e-3)  # damped frequency
    # the fine FE model agrees with the continuous cantilever's first mode
    assert f1 == pytest.approx(params.first_frequency_continuous_rad_s / (2 * np.pi), rel=1e-3)
    # and the envelope decays at zeta * omega_1
    peaks = np.array([np.abs(w[(t > a) & (t < a + period)]).max() for a in (0.02, 0.22)])
    assert np.log(peaks[0] / peaks[1]) / 0.2 == pytest.approx(zeta * 2 * np.pi * f1, rel=0.04)


def test_rejects_a_coarse_plant() -> None:
    with pytest.raises(ValueError, match="n_elements"):
        BeamPlant(BeamParameters(n_elements=4))
