"""Normal estimation on the full plant along the curved paths of `flexserve reproduce` (issue 13): a
circle and a zig-zag on a tilted plane, an arc over the membrane; and the straight-line slide with
no via points is the same slide as before the polyline paths existed. Figures finite and within the
targets the default law meets."""

import numpy as np
import pytest

from flexserve.experiments.normal_paths import PLANE_PATHS, membrane_figures, membrane_path, normal_run, plane_figures, plane_path
from flexserve.sim.scenarios import SurfaceSlide, tilted_plane

pytestmark = pytest.mark.experiment


def test_a_circle_on_a_30_deg_plane_converges_within_0_3_s() -> None:
    f = plane_figures(normal_run(plane_path(30.0, "circle"), seed=2))
    assert all(np.isfinite(v) for v in f.values())
    assert f["initial_deg"] > 20.0  # starts near the tool axis (the tip's settling on contact already moves it a little)
    assert f["converged_s"] < 0.3 and f["final_deg"] < 2.0


def test_a_zig_zag_on_a_45_deg_plane_is_below_2_deg_within_0_3_s_and_held() -> None:
    """At each 90 deg corner the tip sticks while the TCP turns; the contact velocity, the rate of the
    contact point, says so (the TCP's velocity alone threw the error to 8-10 deg at each corner)."""
    f = plane_figures(normal_run(plane_path(45.0, "zigzag"), seed=2))
    assert all(np.isfinite(v) for v in f.values())
    assert f["converged_s"] < 0.3 and f["final_deg"] < 2.0
    assert f["above_after_reached_s"] == 0.0  # held through the three corners


def test_an_arc_over_the_membrane() -> None:
    f = membrane_figures(normal_run(membrane_path("arc"), seed=2)).figures
    assert all(np.isfinite(v) for v in f.values())
    assert f["creases_crossed"] == 2 and f["judged_s"] > 6.0
    assert f["mean_deg"] <= 2.0 and f["max_deg_interior"] <= 5.0
    assert f["reconverge_s"] <= 0.1


def test_polyline_paths_are_continuous_and_a_straight_slide_is_unchanged() -> None:
    straight = SurfaceSlide("plane", tilted_plane(30.0), (0.435, 0.0), (0.465, 0.0))
    polyline = SurfaceSlide("plane", tilted_plane(30.0), (0.435, 0.0), (0.465, 0.0), via_xy_m=((0.45, 0.0),))
    t = np.linspace(*straight.phase_ends_s[1:3], 200)
    np.testing.assert_allclose(polyline.motion(t).position_m, straight.motion(t).position_m, atol=1e-12)
    for name in PLANE_PATHS:
        slide = plane_path(30.0, name)
        t = np.linspace(*slide.phase_ends_s[1:3], 2000)
        step = np.linalg.norm(np.diff(slide.motion(t).position_m, axis=0), axis=1)
        assert step.max() < 3.0 * slide.speed_m_s * (t[1] - t[0])  # no jump along the path
