"""The daemon's configuration: one frozen dataclass per TOML table, validated at start.

``web_config/flexserve.toml`` is the shipped default; it points at the simulated devices on loopback,
so it works as it is. Every error names the key (``[ft_sensor] port = 70000: ...``).
Device tables reuse the clients' own configuration dataclasses, the beam and mount tables the model's,
so there is one definition of each setting.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from flexserve.bus.keys import DEFAULT_ROBOT_ID, validate_robot_id
from flexserve.config_loader import ConfigError, from_mapping, shipped_file
from flexserve.bus.client import zenoh_config
from flexserve.daemon.control_link import ControlLink, ControlSection
from flexserve.core.pipeline import ContactVelocitySource, EstimatorName, PipelineConfig
from flexserve.core.step import StepConfig
from flexserve.devices.netft import NetFTClientConfig
from flexserve.devices.rtde import RTDEClientConfig
from flexserve.estimation.normal import NormalEstimatorConfig
from flexserve.estimation.quasistatic import WrenchNoise
from flexserve.estimation.surfaces import MembraneConfig, MembraneSurface, PlaneSurface
from flexserve.estimation.uio import UIOConfig
from flexserve.model import BeamModel, BeamParameters, ToolMount
from flexserve.ros2.config import Ros2Config

DEFAULT_CONFIG = shipped_file("flexserve.toml")


@dataclass(frozen=True)
class RobotSection:
    id: str = DEFAULT_ROBOT_ID  # key chunk of every Zenoh key: flexserve/<id>/...

    def __post_init__(self) -> None:
        validate_robot_id(self.id)


# Allowed ranges of [estimation]'s start-up and timing keys (a 1e300 s tare would never finish).
ESTIMATION_RANGES: dict[str, tuple[float, float]] = {
    "tare_at_start_s": (0.0, 60.0),
    "robot_stale_after_s": (0.002, 1.0),
    "uio_p_grid_step_N": (0.01, 10.0),
    "uio_p_max_N": (0.0, 100.0),
    "contact_velocity_time_s": (0.0005, 0.1),
    "quasistatic_force_rate_time_s": (0.0, 1.0),
}


@dataclass(frozen=True)
class EstimationSection:
    """How raw samples become estimates (see :class:`flexserve.core.pipeline.PipelineConfig`)."""

    estimators: tuple[EstimatorName, ...] = ("quasistatic", "uio")  # the first is primary; also "kalman"
    sensor_rate_hz: float = 7812.0  # the Axia80's RDT output rate (nominal; the real one is measured)
    estimation_rate_hz: float = 500.0
    force_noise_std_N: float = 0.02  # per raw sample, 1 sigma (weights of the WLS inversion)
    torque_noise_std_Nm: float = 0.0005
    contact_force_threshold_N: float = 0.3
    holder_mass_kg: float = 0.0  # 0 disables holder gravity compensation
    holder_com_sensor_m: tuple[float, float, float] = (0.0, 0.0, 0.02)
    tare_at_start_s: float = 0.3  # tare over this long after the first samples (tool must touch nothing); 0 = no
    robot_stale_after_s: float = 0.05  # F/T samples past the newest robot state, or in a gap between two, this long are "stale"
    uio_p_grid_step_N: float = 0.25  # the UIO's design grid; its designs are made at start over [-p, p_max]
    uio_p_max_N: float = 5.0
    # ṗ_c (eq. 23): the filtered rate of the contact point, or "reported" for eq. 24 as printed
    contact_velocity: ContactVelocitySource = PipelineConfig.contact_velocity
    contact_velocity_time_s: float = PipelineConfig.contact_velocity_time_s
    # the quasi-static estimator's damping correction near buckling; 0 = the static inversion alone
    quasistatic_force_rate_time_s: float = PipelineConfig.quasistatic_force_rate_time_s

    def __post_init__(self) -> None:
        for name, (low, high) in ESTIMATION_RANGES.items():
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and low <= value <= high):
                raise ValueError(f"{name} = {value!r}: must be in [{low:g}, {high:g}]")


@dataclass(frozen=True)
class ReferenceSection:
    """A known surface, for the reference normal and the viewer's mesh; "none" on an unknown part."""

    surface: Literal["none", "membrane", "plane"] = "membrane"
    membrane: MembraneConfig = field(default_factory=lambda: MembraneConfig(origin_m=(0.45, 0.0, 0.0)))
    plane_point_m: tuple[float, float, float] = (0.45, 0.0, 0.0)
    plane_normal: tuple[float, float, float] = (0.3420201433256687, 0.0, 0.9396926207859084)  # 20° tilt

    def build(self) -> MembraneSurface | PlaneSurface | None:
        if self.surface == "membrane":
            return MembraneSurface(self.membrane)
        if self.surface == "plane":
            return PlaneSurface(self.plane_point_m, self.plane_normal)
        return None


@dataclass(frozen=True)
class PublishSection:
    status_rate_hz: float = 5.0
    raw_wrench: bool = True  # publish every raw sample (batched per block) on .../wrench/raw

    def __post_init__(self) -> None:
        if not 0.1 <= self.status_rate_hz <= 50:
            raise ValueError(f"status_rate_hz = {self.status_rate_hz!r}: must be in [0.1, 50]")


@dataclass(frozen=True)
class ZenohSection:
    # a relative path is resolved against the folder of the file that names it; "" = the shipped
    # loopback peer configuration (web_config/zenoh-peer.json5)
    config_file: str = ""


@dataclass(frozen=True)
class DaemonConfig:
    robot: RobotSection = field(default_factory=RobotSection)
    ft_sensor: NetFTClientConfig = field(default_factory=NetFTClientConfig)
    robot_controller: RTDEClientConfig = field(default_factory=RTDEClientConfig)
    beam: BeamParameters = field(default_factory=BeamParameters)
    mount: ToolMount = field(default_factory=ToolMount)
    estimation: EstimationSection = field(default_factory=EstimationSection)
    normal: NormalEstimatorConfig = field(default_factory=NormalEstimatorConfig)
    reference: ReferenceSection = field(default_factory=ReferenceSection)
    publish: PublishSection = field(default_factory=PublishSection)
    zenoh: ZenohSection = field(default_factory=ZenohSection)
    control: ControlSection = field(default_factory=ControlSection)
    ros2: Ros2Config = field(default_factory=Ros2Config)  # ROS 2 over rmw_zenoh's wire formats (off by default)
    source: str = ""  # the file it was read from ("" = built-in defaults)

    def pipeline_config(self) -> PipelineConfig:
        e = self.estimation
        return PipelineConfig(
            beam=self.beam, mount=self.mount, sensor_rate_hz=e.sensor_rate_hz, estimation_rate_hz=e.estimation_rate_hz,
            estimators=e.estimators, noise=WrenchNoise(e.force_noise_std_N, e.torque_noise_std_Nm), normal=self.normal,
            uio=UIOConfig(sample_rate_hz=e.sensor_rate_hz, p_grid_step_N=e.uio_p_grid_step_N, p_max_N=e.uio_p_max_N),
            contact_force_threshold_N=e.contact_force_threshold_N, holder_mass_kg=e.holder_mass_kg,
            holder_com_sensor_m=e.holder_com_sensor_m, contact_velocity=e.contact_velocity,
            contact_velocity_time_s=e.contact_velocity_time_s,
            quasistatic_force_rate_time_s=e.quasistatic_force_rate_time_s or None,
        )

    def step_config(self) -> StepConfig:
        e = self.estimation
        return StepConfig(
            pipeline=self.pipeline_config(), surface=self.reference.build(), surface_name=self.reference.surface,
            robot_stale_after_s=e.robot_stale_after_s, tare_at_start_s=e.tare_at_start_s,
            uio_p_grid_step_N=e.uio_p_grid_step_N, uio_p_max_N=e.uio_p_max_N,
        )

    def zenoh_config_path(self) -> Path:
        if not self.zenoh.config_file:
            return shipped_file("zenoh-peer.json5")
        base = Path(self.source).parent if self.source else DEFAULT_CONFIG.parent
        return (base / self.zenoh.config_file).resolve()


def load_config(path: Path | None = None, overrides: dict[str, dict[str, Any]] | None = None) -> DaemonConfig:
    """Read ``path`` (default: the shipped web_config/flexserve.toml), apply ``overrides`` by table, validate."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    data = read_toml(path)
    for table, values in (overrides or {}).items():
        data.setdefault(table, {}).update(values)
    if "source" in data:
        raise ConfigError(f"{path}: 'source' is not a setting")
    config = from_mapping(DaemonConfig, data, path.name)
    try:  # cross-table checks, after each table validated itself
        config.pipeline_config()
    except ValueError as error:
        raise ConfigError(f"{path.name}: [estimation] {error}") from None
    config = replace(config, source=str(path))
    if config.control.enabled:
        try:
            ControlLink(config.control, BeamModel(config.beam).buckling_load_N())
        except ValueError as error:
            raise ConfigError(f"{path.name}: [control] {error}") from None
    zenoh_file = config.zenoh_config_path()
    if not zenoh_file.is_file():
        raise ConfigError(f"{path.name}: [zenoh] config_file = {config.zenoh.config_file!r}: no such file ({zenoh_file})")
    try:
        zenoh_config(zenoh_file)
    except (ValueError, OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path.name}: [zenoh] config_file = {config.zenoh.config_file!r}: {' '.join(str(error).split())}") from None
    return config


def read_toml(path: Path) -> dict[str, Any]:
    """A TOML file's tables; ConfigError (one line naming the file) for anything that is not TOML text."""
    try:
        text = path.read_bytes().decode("utf-8")
        return tomllib.loads(text)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a configuration file") from None
    except UnicodeDecodeError as error:
        raise ConfigError(f"{path}: not UTF-8 text (byte {error.start}): a TOML file is expected") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML: {error}") from None
    except RecursionError:
        raise ConfigError(f"{path}: not valid TOML: nested too deeply") from None


def config_snapshot(config: DaemonConfig) -> dict[str, Any]:
    """Plain JSON data of a configuration: the ``config`` queryable's answer, stored in recordings."""
    return json.loads(json.dumps(dataclasses.asdict(config), default=lambda o: getattr(o, "name", str(o))))
