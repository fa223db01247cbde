"""flexserve calibrate on simulated recordings of two different tools with known parameters."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import pytest

from flexserve.daemon.config import DaemonConfig, load_config
from flexserve.model import BeamModel, BeamParameters
from flexserve.record import calibrate as calibrate_cli
from flexserve.record.calibrate import CalibrationError, calibrate
from flexserve.record.mcap_io import Recording, RecordingWriter
from flexserve.record.press_scenario import PressRelease
from flexserve.record.simulate import write_plant_recording
from flexserve.sim.contact import ContactParameters
from flexserve.sim.plant import Plant, PlantConfig
from flexserve.sim.scenarios import TOOL_DOWN_ROTVEC

pytestmark = pytest.mark.unit

PAPER_NOZZLE = BeamParameters(n_elements=10)  # L 15 mm, EI 0.0021, rhoA 2.45 kg/m, zeta 0.05: f1 73 Hz
LIGHT_NOZZLE = BeamParameters(length_m=0.02, bending_stiffness_Nm2=0.003, density_kg_m3=1200.0, area_m2=0.3 / 1200.0,
                              damping_zeta1=0.03, n_elements=10)  # f1 140 Hz
SHORT = {"rest_s": 0.3, "press_s": 0.8, "hold_s": 0.05, "ring_s": 0.35}


def record(path: Path, beam: BeamParameters, surface_stiffness_N_m: float, **scenario: object) -> DaemonConfig:
    """A simulated press-and-release recording; the daemon config knows L (measured), not EI or rhoA."""
    tip_stiffness = 3 * beam.bending_stiffness_Nm2 / beam.length_m**3
    script = PressRelease(beam=beam, **({"depth_m": 2.0 / tip_stiffness} | SHORT | scenario))
    # coarse axial-force bins: fewer beam discretisations to compute (p stays near 0 in the press)
    plant = Plant(script, PlantConfig(beam=beam, contact=ContactParameters(stiffness_N_m=surface_stiffness_N_m), axial_resolution_N=0.25))
    default = load_config()
    config = dataclasses.replace(default, beam=dataclasses.replace(default.beam, length_m=beam.length_m))
    write_plant_recording(path, plant, script.duration_s, config, truth=False)
    return config


@pytest.fixture(scope="module")
def paper_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, DaemonConfig]:
    path = tmp_path_factory.mktemp("calibrate") / "paper.mcap"
    return path, record(path, PAPER_NOZZLE, 2e5)


@pytest.mark.parametrize("beam, surface_N_m", [(PAPER_NOZZLE, 2e5), (LIGHT_NOZZLE, 1e5)], ids=["paper-nozzle", "light-nozzle"])
def test_identifies_ei_frequency_mass_and_damping_within_3_percent(tmp_path: Path, beam: BeamParameters, surface_N_m: float,
                                                                   paper_recording: tuple[Path, DaemonConfig],
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    if beam is PAPER_NOZZLE:
        path, config = paper_recording
    else:
        path = tmp_path / "press.mcap"
        config = record(path, beam, surface_N_m)
    result = calibrate(Recording(path), config)  # the surface taken as rigid (the plant's is 0.5-1 % compliant)
    f1 = BeamModel(beam).eigenfrequencies_hz(0.0)[0]
    assert result.bending_stiffness_Nm2 == pytest.approx(beam.bending_stiffness_Nm2, rel=0.03)
    assert result.first_frequency_hz == pytest.approx(f1, rel=0.03)
    assert result.mass_per_length_kg_m == pytest.approx(beam.mass_per_length_kg_m, rel=0.03)
    assert result.damping_zeta1 == pytest.approx(beam.damping_zeta1, rel=0.03)
    # the surface's compliance removed in series leaves the noise (R^2 0.998 at 0.02 N)
    corrected = calibrate(Recording(path), config, surface_stiffness_N_m=surface_N_m)
    assert corrected.bending_stiffness_Nm2 == pytest.approx(beam.bending_stiffness_Nm2, rel=0.01)

    # the command prints a [beam] table that the config loader accepts and that reproduces the tool
    assert calibrate_cli.run(argparse.Namespace(recording=path, config=None, length_m=None, surface_stiffness=float("inf"))) == 0
    table = capsys.readouterr().out
    written = tmp_path / "calibrated.toml"
    written.write_text(table)
    (tmp_path / "zenoh-peer.json5").write_text("{}")  # the loader checks the [zenoh] file exists beside it
    loaded = load_config(written)
    identified = loaded.beam
    # the [estimation] noise lines: the simulated Axia80's white noise, 0.02 N and 0.0005 N m
    assert loaded.estimation.force_noise_std_N == pytest.approx(0.02, rel=0.15)
    assert loaded.estimation.torque_noise_std_Nm == pytest.approx(0.0005, rel=0.15)
    assert "root moment per newton says" in table
    assert identified.length_m == beam.length_m
    assert identified.bending_stiffness_Nm2 == pytest.approx(beam.bending_stiffness_Nm2, rel=0.03)
    assert identified.mass_per_length_kg_m == pytest.approx(beam.mass_per_length_kg_m, rel=0.03)
    assert BeamModel(dataclasses.replace(identified, n_elements=10)).eigenfrequencies_hz(0.0)[0] == pytest.approx(f1, rel=0.03)


def copy_until(source: Path, target: Path, until_s: float) -> None:
    """The first ``until_s`` of a recording (by sample time), as a recording of its own."""
    recording = Recording(source)
    start = None
    with RecordingWriter(target, robot_id=recording.robot_id, source="test", samples=False) as writer:
        for item in recording.messages():
            start = item.log_time_ns if start is None else start
            if item.log_time_ns - start <= until_s * 1e9:
                writer.write_payload(item.message_type, item.payload, item.log_time_ns, item.publish_time_ns)


def test_no_release_no_press_and_an_axial_press_are_refused_with_the_reason(tmp_path: Path, paper_recording: tuple[Path, DaemonConfig]) -> None:
    script = PressRelease(**SHORT)
    full, config = paper_recording
    # pressed and held, cut before the tip reaches the ledge: never released
    copy_until(full, tmp_path / "held.mcap", script.release_time_s - 0.1)
    with pytest.raises(CalibrationError, match="no usable tap or release"):
        calibrate(Recording(tmp_path / "held.mcap"), config)
    # only the rest before the press: nothing pressed, nothing released
    copy_until(full, tmp_path / "rest.mcap", script.rest_s)
    with pytest.raises(CalibrationError, match="no usable tap or release"):
        calibrate(Recording(tmp_path / "rest.mcap"), config)
    # tool pointing down onto the floor: an axial press, which says nothing about EI
    quick = {"rest_s": 0.25, "press_s": 0.4, "hold_s": 0.05, "ring_s": 0.15}
    record(tmp_path / "axial.mcap", PAPER_NOZZLE, 2e5, **quick, rotvec=TOOL_DOWN_ROTVEC, depth_m=1e-5)  # 2 N on the floor
    with pytest.raises(CalibrationError, match="along the tool axis"):
        calibrate(Recording(tmp_path / "axial.mcap"), config)
    assert calibrate_cli.run(argparse.Namespace(recording=tmp_path / "axial.mcap", config=None, length_m=None,
                                                surface_stiffness=float("inf"))) == 2
