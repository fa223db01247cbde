import pytest

from flexserve.model import BeamParameters

pytestmark = pytest.mark.unit


def test_paper_defaults():
    p = BeamParameters()
    assert p.mass_per_length_kg_m == pytest.approx(2.4504)
    assert p.euler_buckling_load_N == pytest.approx(23.03, rel=1e-3)


@pytest.mark.parametrize(
    "kwargs, key",
    [
        ({"length_m": -1.0}, "length_m"),
        ({"bending_stiffness_Nm2": 0.0}, "bending_stiffness_Nm2"),
        ({"area_m2": float("nan")}, "area_m2"),
        ({"n_elements": 0}, "n_elements"),
        ({"n_elements": 2.0}, "n_elements"),
        ({"damping_zeta1": 1.5}, "damping_zeta1"),
        ({"damping_zeta1": None}, "exactly one"),
        ({"damping_alpha_m_Ns_m2": 3.0}, "exactly one"),
    ],
)
def test_invalid_values_name_the_key(kwargs, key):
    with pytest.raises(ValueError, match=key):
        BeamParameters(**kwargs)


def test_alpha_m_given_directly():
    assert BeamParameters(damping_zeta1=None, damping_alpha_m_Ns_m2=7.0).alpha_m_Ns_m2 == 7.0
