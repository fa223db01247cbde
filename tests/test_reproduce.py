"""`flexserve reproduce` prints the documented JSON members; the membrane run meets the paper's figures."""

import json

import pytest

from flexserve.cli import main
from flexserve.reproduce import membrane_normal_experiment


class _Figures:
    figures = {"force_setpoint_N": 2.0, "force_rms_error_N": 0.1, "force_max_error_N": 0.2, "force_rms_error_interior_N": 0.05,
               "force_max_error_interior_N": 0.1, "path_rms_error_mm": 0.1, "path_max_error_mm": 0.2, "normal_mean_error_deg": 4.0,
               "normal_max_error_deg": 9.0, "time_in_contact_s": 9.0, "contact_fraction": 1.0, "path_completed": True,
               "speed_mm_s": 8.0, "transport_delay_ms": 14.0}


CLOSED_LOOP = _Figures()  # the closed loop has its own tests (tests/control); here only the report's shape


@pytest.fixture(scope="module")
def membrane():
    return membrane_normal_experiment(seed=1)


def test_membrane_normal_error_within_the_papers_experiment(membrane):
    f = membrane.figures
    assert f["judged_s"] > 6.0
    assert f["mean_deg"] < 8.02 and f["std_deg"] < 5.0 and f["max_deg"] < 20.0


def test_json_output_has_the_documented_members(capsys, monkeypatch, membrane):
    monkeypatch.setattr("flexserve.reproduce.membrane_normal_experiment", lambda seed: membrane)
    monkeypatch.setattr("flexserve.experiments.control_experiment.closed_loop_experiment", lambda surface, seed: CLOSED_LOOP)
    assert main(["reproduce", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("uio_noise_free", "uio_noisy", "robust_noisy"):
        assert set(report[key]) >= {"deflection_rms_pct", "force_rms_pct"}
    assert set(report["normal_membrane"]) >= {"mean_deg", "std_deg", "max_deg"}
    assert report["closed_loop_membrane"]["force_rms_error_N"] == 0.1
    assert report["uio_noise_free"]["deflection_rms_pct"] <= 0.1 and report["uio_noise_free"]["force_rms_pct"] <= 2
    assert report["robust_noisy"]["deflection_rms_pct"] <= 1.5 and report["robust_noisy"]["force_rms_pct"] <= 2
    # the finding: the paper's observer amplifies Axia80-class noise by orders of magnitude
    assert report["uio_noisy"]["force_rms_pct"] > 50 * report["robust_noisy"]["force_rms_pct"]


def test_plots_are_written(tmp_path, monkeypatch, membrane):
    pytest.importorskip("matplotlib")
    monkeypatch.setattr("flexserve.reproduce.membrane_normal_experiment", lambda seed: membrane)
    monkeypatch.setattr("flexserve.experiments.control_experiment.closed_loop_experiment", lambda surface, seed: CLOSED_LOOP)
    assert main(["reproduce", "--plots", str(tmp_path)]) == 0
    assert {p.name for p in tmp_path.iterdir()} == {"fig6_tip_force.png", "fig9_membrane_normal.png"}
