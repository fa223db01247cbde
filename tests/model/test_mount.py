"""Sensor wrench ↔ beam root quantities through the rigid holder (docs/model.md §4)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flexserve.model import BeamModel, BeamParameters, ToolMount

pytestmark = pytest.mark.unit

L = BeamParameters().length_m


def rigid_tool_sensor_reading(mount: ToolMount, tip_force_nozzle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What a rigid tool applies to the sensor when the surface pushes its tip with ``tip_force_nozzle``."""
    f_s = mount.R_sensor_nozzle @ tip_force_nozzle
    tip_in_sensor = mount.r_sensor_root_m + mount.R_sensor_nozzle @ np.array([L, 0.0, 0.0])
    return f_s, np.cross(tip_in_sensor, f_s)


MOUNTS = [
    ToolMount(),
    ToolMount(sensor_to_nozzle_rotvec=(0.0, 0.0, 0.0), sensor_to_nozzle_offset_m=(0.03, 0.0, 0.0)),
    ToolMount(sensor_to_nozzle_rotvec=tuple(Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_rotvec()),
              sensor_to_nozzle_offset_m=(0.01, -0.02, 0.06)),
]


@pytest.mark.parametrize("mount", MOUNTS)
def test_unit_push_at_tip_maps_to_clamp_reaction(mount):
    """A +1 N push at the tip along b gives Q_m = (-1 N, -L·1 N) in that plane and 0 in the other."""
    for plane, direction in enumerate([np.array([0, 1.0, 0]), np.array([0, 0, 1.0])]):
        q_m, p = mount.wrench_to_root(*rigid_tool_sensor_reading(mount, direction))
        np.testing.assert_allclose(q_m[plane], [-1.0, -L], atol=1e-12)
        np.testing.assert_allclose(q_m[1 - plane], [0.0, 0.0], atol=1e-12)
        assert p == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("mount", MOUNTS)
def test_axial_push_is_compression(mount):
    """The surface pushing the tip towards the flange (force along -a) is p = +1 N."""
    _, p = mount.wrench_to_root(*rigid_tool_sensor_reading(mount, np.array([-1.0, 0, 0])))
    assert p == pytest.approx(1.0)


def test_default_mount_signs_match_model_notes():
    """Tool along the sensor z axis: the z-x plane reads (-F_x, -tau_y), the z-y plane (-F_y, +tau_x), p = -F_z."""
    mount = ToolMount(sensor_to_nozzle_offset_m=(0.0, 0.0, 0.0))
    f = np.array([0.3, -0.2, 0.7])
    tau = np.array([0.01, 0.02, 0.0])
    q_m, p = mount.wrench_to_root(f, tau)
    np.testing.assert_allclose(q_m[0], [-f[0], -tau[1]])  # plane y = sensor x direction
    np.testing.assert_allclose(q_m[1], [-f[1], tau[0]])  # plane z = sensor y direction
    assert p == pytest.approx(-f[2])


@pytest.mark.parametrize("mount", MOUNTS)
def test_round_trip_through_flexible_beam(mount):
    """A static FE beam reaction mapped to the sensor and back is unchanged; blocks work too."""
    model = BeamModel(BeamParameters(n_elements=4))
    p = np.array([0.0, 2.0, 4.0])
    forces = np.array([[0.5, -0.2], [1.0, 0.3], [-0.4, 0.8]])
    q_m = np.stack([[model.root_reaction_static(model.static_deflection(forces[i, j], p[i]), p[i]) for j in range(2)] for i in range(3)])
    f_s, tau_s = mount.wrench_to_root.__self__.root_to_wrench(q_m, p)
    back, p_back = mount.wrench_to_root(f_s, tau_s)
    np.testing.assert_allclose(back, q_m, atol=1e-12)
    np.testing.assert_allclose(p_back, p, atol=1e-12)


def test_nozzle_in_tcp_frame_composes_both_offsets():
    mount = ToolMount()
    np.testing.assert_allclose(mount.r_tcp_nozzle_m, [0.0, 0.0, 0.0754])
    np.testing.assert_allclose(mount.R_tcp_nozzle[:, 0], [0, 0, 1], atol=1e-12)  # tool axis = TCP z


@pytest.mark.parametrize("field", ["tcp_to_sensor_rotvec", "sensor_to_nozzle_offset_m"])
def test_bad_vectors_name_the_key(field):
    with pytest.raises(ValueError, match=field):
        ToolMount(**{field: (1.0, 2.0)})
