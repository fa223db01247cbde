"""Every Zenoh key expression flexserve uses, in one place.

All keys of one daemon live under ``flexserve/<robot_id>/``:

==========================  ==========  =====================================================
key (after the prefix)      kind        payload (:mod:`flexserve.bus.schema`)
==========================  ==========  =====================================================
``wrench/raw``              put         :class:`WrenchBatch` (binary), one per F/T block
``robot/state``             put         :class:`RobotState` (binary), the packages of one loop iteration
``estimate``                put         :class:`Estimate` (binary), one per estimator and estimation block
``reference/normal``        put         :class:`ReferenceNormal` (JSON), if a surface is set
``status``                  put         :class:`Status` (JSON), 1-10 Hz
``sim/status``              put         :class:`SimStatus` (JSON), ~1 Hz, from the simulator
``alive``                   liveliness  token held while the daemon runs (no payload)
``config``                  queryable   reply :class:`ConfigSnapshot`
``@cmd/tare``               queryable   reply :class:`CommandReply`
``@cmd/reset``              queryable   reply :class:`CommandReply` (resets the normal estimator)
``@cmd/gains``              queryable   query payload :class:`Gains`, reply :class:`CommandReply`
``@cmd/control``            queryable   reply :class:`CommandReply` (re-arms a stopped controller)
==========================  ==========  =====================================================

Commands sit under the *verbatim* chunk ``@cmd``: in Zenoh a chunk that starts with ``@`` is only
matched by itself, never by ``*`` or ``**``. So ``GET flexserve/**`` (or a recorder subscribing to
``flexserve/<robot_id>/**``) can never reach a command: a command is reachable only by its exact key
``flexserve/<robot_id>/@cmd/<name>``, and its query must carry an explicit payload
(:meth:`flexserve.bus.client.Bus.serve_command`). Access-control rules name them through
:data:`COMMAND_WILDCARD` for the same reason.

``robot_id`` must be one safe key chunk: 1-64 characters from ``[A-Za-z0-9_.-]``, starting with a
letter or digit (no ``/``, no wildcard ``*``/``$``, no ``?``/``#`` that selectors reserve).
Discovery: ``flexserve/*/alive`` matches every running daemon's liveliness token.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "flexserve"
DEFAULT_ROBOT_ID = "ur5e"  # the robot id when none is configured (daemon, viewer, simulator)
ROBOT_ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")

WRENCH_RAW = "wrench/raw"
ROBOT_STATE = "robot/state"
ESTIMATE = "estimate"
REFERENCE_NORMAL = "reference/normal"
STATUS = "status"
ALIVE = "alive"
CONFIG = "config"
COMMAND_CHUNK = "@cmd"  # verbatim: no wildcard matches it
CMD_TARE = f"{COMMAND_CHUNK}/tare"
CMD_RESET = f"{COMMAND_CHUNK}/reset"
CMD_GAINS = f"{COMMAND_CHUNK}/gains"
CMD_CONTROL = f"{COMMAND_CHUNK}/control"
SIM_TRUTH = "sim/truth"  # the simulator's plant truth (PlantTruth), for recordings and replay
SIM_STATUS = "sim/status"  # the simulator's real-time health (SimStatus), when it is given a bus

COMMANDS = ("tare", "reset", "gains", "control")

#: liveliness wildcard matching every daemon's token (``get`` it to list live robots)
ALIVE_WILDCARD = f"{ROOT}/*/{ALIVE}"

#: every command of every robot, spelled with the verbatim chunk (``**`` alone never matches it)
COMMAND_WILDCARD = f"{ROOT}/*/{COMMAND_CHUNK}/*"


def validate_robot_id(robot_id: object) -> str:
    """Return ``robot_id`` if it is a safe single key chunk, else raise ValueError naming it."""
    if not isinstance(robot_id, str) or ROBOT_ID_PATTERN.fullmatch(robot_id) is None:
        raise ValueError(
            f"robot_id = {robot_id!r}: must be 1-64 characters from [A-Za-z0-9_.-] starting with a "
            "letter or digit (one Zenoh key chunk: no '/', '*', '$', '?', '#')"
        )
    return robot_id


def robot_prefix(robot_id: str) -> str:
    """``flexserve/<robot_id>``."""
    return f"{ROOT}/{validate_robot_id(robot_id)}"


def robot_wildcard(robot_id: str) -> str:
    """``flexserve/<robot_id>/**``: every stream, token and ``config`` of one daemon, never a command."""
    return f"{robot_prefix(robot_id)}/**"


def any_robot(suffix: str) -> str:
    """``flexserve/*/<suffix>``: one stream of every robot, e.g. ``any_robot(STATUS)``."""
    return f"{ROOT}/*/{suffix}"


def robot_id_from_key(key_expr: str) -> str:
    """The robot id of a concrete ``flexserve/<robot_id>/...`` key; ValueError if it is not one."""
    parts = str(key_expr).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"key {key_expr!r} is not under '{ROOT}/<robot_id>/'")
    return validate_robot_id(parts[1])


@dataclass(frozen=True)
class RobotKeys:
    """The concrete keys of one daemon, e.g. ``RobotKeys("ur5e-1").estimate``."""

    robot_id: str

    def __post_init__(self) -> None:
        validate_robot_id(self.robot_id)

    def key(self, suffix: str) -> str:
        return f"{ROOT}/{self.robot_id}/{suffix}"

    @property
    def wrench_raw(self) -> str:
        return self.key(WRENCH_RAW)

    @property
    def robot_state(self) -> str:
        return self.key(ROBOT_STATE)

    @property
    def estimate(self) -> str:
        return self.key(ESTIMATE)

    @property
    def reference_normal(self) -> str:
        return self.key(REFERENCE_NORMAL)

    @property
    def status(self) -> str:
        return self.key(STATUS)

    @property
    def alive(self) -> str:
        return self.key(ALIVE)

    @property
    def config(self) -> str:
        return self.key(CONFIG)

    def command(self, name: str) -> str:
        """``flexserve/<robot_id>/@cmd/<name>`` for name in :data:`COMMANDS`."""
        if name not in COMMANDS:
            raise ValueError(f"command = {name!r}: must be one of {', '.join(COMMANDS)}")
        return self.key(f"{COMMAND_CHUNK}/{name}")
