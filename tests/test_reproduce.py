"""`flexserve reproduce` prints the documented JSON members; the membrane run meets the paper's figures
and issue 13's targets; the figures are written."""

import json

import numpy as np
import pytest

from flexserve.cli import main
from flexserve.experiments.normal_paths import NormalRun
from flexserve.reproduce import membrane_normal_experiment

pytestmark = pytest.mark.experiment


class _Figures:
    figures = {"force_setpoint_N": 2.0, "force_rms_error_N": 0.1, "force_max_error_N": 0.2, "force_rms_error_interior_N": 0.05,
               "force_max_error_interior_N": 0.1, "path_rms_error_mm": 0.1, "path_max_error_mm": 0.2, "normal_mean_error_deg": 4.0,
               "normal_max_error_deg": 9.0, "time_in_contact_s": 9.0, "contact_fraction": 1.0, "path_completed": True,
               "speed_mm_s": 8.0, "transport_delay_ms": 14.0}


CLOSED_LOOP = _Figures()  # the closed loop has its own tests (tests/control); here only the report's shape


@pytest.fixture(scope="module")
def membrane():
    return membrane_normal_experiment(seed=1)


def test_membrane_normal_error_within_the_papers_experiment_and_issue_13(membrane):
    f = membrane.figures
    assert f["judged_s"] > 6.0 and f["creases_crossed"] == 2
    assert f["mean_deg"] < 8.02 and f["std_deg"] < 5.0 and f["max_deg"] < 20.0
    assert f["mean_deg"] <= 2.0 and f["max_deg_interior"] <= 5.0  # >= 5 mm from a crease
    assert f["reconverge_s"] < 0.1  # issue 13: back below 5 deg within 0.1 s after a crease


def _stub_normal_rows(membrane):
    plane = NormalRun(np.linspace(1.3, 2.3, 50), np.tile([0, 0, 1.0], (50, 1)), np.tile([0, 0, 1.0], (50, 1)),
                      np.linspace(10, 0, 50), np.zeros((50, 2)), 1.3, 3.8)

    def normal_rows(seed, progress, line):
        return ({"membrane_line": membrane.figures, "planes": {"10_deg_fall_line": {
                    "converged_s": 0.1, "reached_s": 0.1, "max_deg_after_reached": 1.0, "above_after_reached_s": 0.0,
                    "final_deg": 0.0, "initial_deg": 10.0, "slide_s": 2.5}}},
                {"line": membrane}, {"10_deg_fall_line": plane})
    return normal_rows


def _patch(monkeypatch, membrane):
    monkeypatch.setattr("flexserve.reproduce.membrane_normal_experiment", lambda seed, **kw: membrane)
    monkeypatch.setattr("flexserve.reproduce.normal_rows", _stub_normal_rows(membrane))
    monkeypatch.setattr("flexserve.experiments.control_experiment.closed_loop_experiment", lambda surface, seed: CLOSED_LOOP)


def test_json_output_has_the_documented_members(capsys, monkeypatch, membrane):
    _patch(monkeypatch, membrane)
    assert main(["reproduce", "--json"]) == 0
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert "reproduce [1/" in captured.err  # progress on stderr
    for key in ("uio_noise_free", "uio_noisy", "robust_noisy"):
        assert set(report[key]) >= {"deflection_rms_pct", "force_rms_pct"}
    assert set(report["normal_membrane"]) >= {"mean_deg", "std_deg", "max_deg", "max_deg_interior", "reconverge_s"}
    assert report["closed_loop_membrane"]["force_rms_error_N"] == 0.1
    assert report["uio_noise_free"]["deflection_rms_pct"] <= 0.1 and report["uio_noise_free"]["force_rms_pct"] <= 2
    assert report["robust_noisy"]["deflection_rms_pct"] <= 1.5 and report["robust_noisy"]["force_rms_pct"] <= 2
    # the finding: the paper's observer amplifies Axia80-class noise by orders of magnitude
    assert report["uio_noisy"]["force_rms_pct"] > 50 * report["robust_noisy"]["force_rms_pct"]
    # issue 13: the dynamic estimator's targets, the 2-element model near buckling, the tool check
    dynamic = report["dynamic_force"]
    assert set(dynamic) == {"1_hz", "5_hz", "10_hz", "20_hz", "step_2N"}
    assert dynamic["5_hz"]["kalman"]["force_rms_pct"] <= 1.0 and dynamic["20_hz"]["kalman"]["force_rms_pct"] <= 3.0
    assert dynamic["step_2N"]["kalman"]["settle_published_s"] <= 0.05
    buckling = report["buckling"]
    assert buckling["quasistatic_2_elements"]["deflection_rms_pct"] <= 0.5 <= buckling["quasistatic_1_elements"]["deflection_rms_pct"]
    # issue 13: the force bias at 0.8 P_cr is the damping's lag, which the correction removes (more elements do not)
    assert buckling["quasistatic_2_elements"]["force_rms_pct"] <= 0.5 <= buckling["quasistatic_2_elements_static"]["force_rms_pct"]
    tool = report["tool"]
    assert tool["long_tool_configured"]["note"] == "" and "does not match" in tool["long_tool_defaults"]["note"]
    np.testing.assert_allclose(tool["tare_noise"]["measured_std"], tool["tare_noise"]["true_std"], rtol=0.1)
    assert report["paper"]["normal_membrane"]["mean_deg"] == 8.02


def test_plots_are_written(tmp_path, monkeypatch, membrane, capsys):
    pytest.importorskip("matplotlib")
    _patch(monkeypatch, membrane)
    monkeypatch.setattr("flexserve.plots.closed_loop_figure", lambda path, result: path.write_bytes(b"") or path)
    assert main(["reproduce", "--plots", str(tmp_path)]) == 0
    assert {p.name for p in tmp_path.iterdir()} == {"fig6_tip_force.png", "fig9_membrane_normal.png", "normal_membrane_paths.png",
                                                   "normal_planes.png", "dynamic_tip_force.png", "closed_loop_membrane.png"}
