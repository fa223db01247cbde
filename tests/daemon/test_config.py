"""The daemon configuration: shipped file loads as it is; every bad value is refused naming its key."""

import argparse

import pytest

from flexserve.config_loader import ConfigError
from flexserve.daemon.cli import add_arguments, overrides_from
from flexserve.daemon.config import load_config

pytestmark = pytest.mark.unit


def write(tmp_path, text):
    path = tmp_path / "flexserve.toml"
    path.write_text(text)
    return path


def test_shipped_config_loads_and_points_at_loopback():
    config = load_config()
    assert config.ft_sensor.host == "127.0.0.1" and config.ft_sensor.bind_host == "127.0.0.1"
    assert config.robot_controller.host == "127.0.0.1"
    assert config.zenoh_config_path().is_file()
    assert config.pipeline_config().estimators[0] == "quasistatic"


@pytest.mark.parametrize(
    "text, words",
    [
        ("[ft_sensor]\nport = 70000\n", ["ft_sensor", "port", "70000"]),
        ("[ft_sensor]\nhost = 5\n", ["ft_sensor.host", "5", "string"]),
        ("[robot_controller]\nfrequency_hz = 1000.0\n", ["robot_controller", "1000"]),
        ("[beam]\nn_elements = 0\n", ["beam", "n_elements"]),
        ("[mount]\ntcp_to_sensor_offset_m = [0.0, 0.1]\n", ["mount.tcp_to_sensor_offset_m", "3 values"]),
        ("[estimation]\nestimators = ['magic']\n", ["estimation.estimators", "magic"]),
        ("[estimation]\nestimation_rate_hz = 9000.0\n", ["estimation", "estimation_rate_hz"]),
        ("[normal]\nweighting = 'fast'\n", ["normal.weighting", "fast"]),
        ("[normal]\ngama1 = 3.0\n", ["normal", "gama1", "gamma1"]),
        ("[reference]\nsurface = 'sphere'\n", ["reference.surface", "sphere"]),
        ("[publish]\nstatus_rate_hz = 0.0\n", ["publish", "status_rate_hz"]),
        ("[robto]\nid = 'x'\n", ["robto", "unknown"]),
        ("[robot]\nid = 'cell/1'\n", ["robot", "robot_id", "cell/1"]),
        ("[robot\nid = 'x'\n", ["not valid TOML"]),
    ],
)
def test_errors_name_the_key_and_value(tmp_path, text, words):
    with pytest.raises(ConfigError) as error:
        load_config(write(tmp_path, text))
    for word in words:
        assert word in str(error.value)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_config(tmp_path / "absent.toml")


def test_overrides_from_the_command_line(tmp_path):
    config = load_config(write(tmp_path, "[robot]\nid = 'cell1'\n"), {"ft_sensor": {"host": "192.0.2.7"}})
    assert config.robot.id == "cell1" and config.ft_sensor.host == "192.0.2.7"


def test_command_line_flags_map_onto_their_keys(tmp_path):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--ft-rate", "3906", "--enable-control", "--estimators", "quasistatic", "--robot-id", "cell2"])
    config = load_config(write(tmp_path, ""), overrides_from(args))
    assert config.estimation.sensor_rate_hz == 3906.0 and config.control.enabled
    assert config.estimation.estimators == ("quasistatic",) and config.robot.id == "cell2"
    assert not load_config(write(tmp_path, ""), overrides_from(parser.parse_args([]))).control.enabled  # off unless asked


def test_internal_rate_error_names_the_key(tmp_path):
    with pytest.raises(ConfigError, match="internal_rate_hz"):
        load_config(write(tmp_path, "[ft_sensor]\ninternal_rate_hz = 0.0\n"))


def test_a_nested_table_keeps_its_sections_defaults(tmp_path):
    """[control] gives its controller a 0.15 s estimate age (ControllerConfig's own is 0.05 s):
    setting one gain in [control.controller] must not bring back the class default of the others."""
    config = load_config(write(tmp_path, "[control.controller]\nforce_kp_m_per_N_s = 1e-3\n"))
    assert config.control.controller.force_kp_m_per_N_s == 1e-3
    assert config.control.controller.max_estimate_age_s == load_config(write(tmp_path, "")).control.controller.max_estimate_age_s == 0.15
    with pytest.raises(ConfigError, match="force_kp_m_per_N_s"):
        load_config(write(tmp_path, "[control.controller]\nforce_kp_m_per_N_s = -1.0\n"))
