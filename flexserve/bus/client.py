"""A Zenoh session that speaks flexserve messages: subscribe and decode, discover, call commands.

``Bus`` wraps one ``zenoh.Session``. Subscribers get decoded :mod:`flexserve.bus.schema` messages;
the daemon side (publishers, the liveliness token, command queryables) goes through the same object
so that every entity is undeclared when the bus closes. Always use it as a context manager (or
``close()`` in ``finally``): a Python-callback queryable still declared at interpreter exit hangs the
process (zenoh-python runs those callbacks on a non-daemon thread that interpreter exit joins).

Commands live under the verbatim ``@cmd`` chunk (:mod:`flexserve.bus.keys`):
:meth:`Bus.serve_command` answers only a query that names the command's exact key and carries a
payload, so no wildcard query and no empty query runs one.

Config traps: :func:`zenoh_config` never leaves zenoh's own defaults for the keys that
bite. Unless the source sets them explicitly, ``mode`` is ``"peer"``, ``listen/endpoints`` is ``[]``
(zenoh's default listens on ``tcp/[::]:0``, every interface) and ``scouting/multicast/enabled`` is
``false`` (zenoh's default scouts the LAN). ``connect/endpoints`` defaults to ``[]`` already.

    with Bus({"connect": {"endpoints": ["tcp/127.0.0.1:7447"]}}) as bus:
        print(bus.live_robots())
        viewer = bus.subscribe("ur5e", Estimate, newest_only=True)   # RingChannel(1)
        recorder = bus.subscribe("ur5e", WrenchBatch)                 # FIFO, nothing skipped
        estimate = viewer.recv(timeout_s=1.0)
        reply = bus.command("ur5e", "gains", Gains(robot_id="ur5e", stamp_ns=time.time_ns(),
                                                     gamma1=25.0, gamma2=25.0, beta=5.0))
        reply = bus.command("ur5e", "reset")       # payload: command_request("reset")

With access control on (deploy/, docs/security.md) a command needs an operator identity: an
anonymous session's command query is dropped by the router and ends in ``TimeoutError``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, Self

import zenoh

from flexserve.bus import keys
from flexserve.bus.schema import (
    CommandReply,
    ConfigSnapshot,
    Estimate,
    Message,
    ReferenceNormal,
    RobotState,
    SchemaError,
    SimStatus,
    Status,
    WrenchBatch,
    decode,
    encode,
)

#: the stream key suffix (flexserve/<robot>/<suffix>) of each published message type
STREAM_KEYS: dict[type[Message], str] = {
    WrenchBatch: keys.WRENCH_RAW,
    RobotState: keys.ROBOT_STATE,
    Estimate: keys.ESTIMATE,
    ReferenceNormal: keys.REFERENCE_NORMAL,
    Status: keys.STATUS,
    SimStatus: keys.SIM_STATUS,
}

_FIFO_CAPACITY = 256
_POLL_S = 0.0005


def zenoh_config(source: Mapping[str, Any] | str | Path | zenoh.Config) -> zenoh.Config:
    """A zenoh.Config from a dict (e.g. a TOML table), JSON5 text (str) or a JSON5 file (Path).

    Unset trap keys get the safe values listed in the module docstring; explicit values are kept.
    ValueError (naming the source) if zenoh rejects the config.
    """
    if isinstance(source, zenoh.Config):
        config = source
    else:
        if isinstance(source, Mapping):
            text, origin = json.dumps(source), "config dict"
        elif isinstance(source, Path):
            text, origin = source.read_text(), str(source)
        else:
            text, origin = str(source), "JSON5 text"
        try:
            config = zenoh.Config.from_json5(text)
        except zenoh.ZError as error:
            raise ValueError(f"zenoh config ({origin}) rejected: {error}") from None
    if json.loads(config.get_json("mode")) is None:
        config.insert_json5("mode", '"peer"')
    if not isinstance(json.loads(config.get_json("listen/endpoints")), list):  # unset: per-mode wildcard default
        config.insert_json5("listen/endpoints", "[]")
    if json.loads(config.get_json("scouting/multicast/enabled")) is None:
        config.insert_json5("scouting/multicast/enabled", "false")
    return config


def _encoding(message_type: type[Message]) -> zenoh.Encoding:
    base = zenoh.Encoding.APPLICATION_OCTET_STREAM if message_type.BINARY else zenoh.Encoding.APPLICATION_JSON
    return base.with_schema(f"flexserve.{message_type.__name__}")


class Subscription:
    """Decoded messages of one key. Malformed payloads are counted (and the last error kept), never raised."""

    def __init__(self, subscriber: zenoh.Subscriber, message_type: type[Message]):
        self._subscriber = subscriber
        self.message_type = message_type
        self.key_expr = str(subscriber.key_expr)
        self.received = 0
        self.malformed = 0
        self.last_error = ""
        self._closed = False

    def _decode(self, sample: zenoh.Sample) -> Message | None:
        try:
            msg = decode(sample.payload.to_bytes(), self.message_type)
        except SchemaError as error:
            self.malformed += 1
            self.last_error = f"{sample.key_expr}: {error}"
            return None
        self.received += 1
        return msg

    def try_recv(self) -> Message | None:
        """The next queued message, or None if there is none now."""
        while not self._closed:
            sample = self._subscriber.handler.try_recv()
            if sample is None:
                return None
            msg = self._decode(sample)
            if msg is not None:
                return msg
        return None

    def recv(self, timeout_s: float) -> Message | None:
        """The next message, waiting at most ``timeout_s`` (None on timeout or once closed)."""
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self.try_recv()
            if msg is not None or self._closed or time.monotonic() >= deadline:
                return msg
            time.sleep(_POLL_S)

    def drain(self) -> list[Message]:
        """Every message queued now (a recorder's block read)."""
        out = []
        while (msg := self.try_recv()) is not None:
            out.append(msg)
        return out

    def __iter__(self) -> Iterator[Message]:
        """Block for each message until the subscription (or its bus) is closed."""
        while not self._closed:
            try:
                sample = self._subscriber.handler.recv()
            except zenoh.ZError:  # channel closed by undeclare
                return
            msg = self._decode(sample)
            if msg is not None:
                yield msg

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._subscriber.undeclare()


class MessagePublisher:
    """Publishes one message type of one robot; checks type and robot id of what it is given."""

    def __init__(self, publisher: zenoh.Publisher, robot_id: str, message_type: type[Message]):
        self._publisher = publisher
        self.robot_id = robot_id
        self.message_type = message_type
        self.key_expr = str(publisher.key_expr)
        self._closed = False

    @property
    def matching(self) -> bool:
        """True once at least one subscriber matches (declarations propagate asynchronously)."""
        return bool(self._publisher.matching_status.matching)

    def put(self, msg: Message) -> None:
        if type(msg) is not self.message_type or msg.robot_id != self.robot_id:
            raise ValueError(
                f"{self.key_expr} publishes {self.message_type.__name__} of robot_id {self.robot_id!r}, "
                f"got {type(msg).__name__} of robot_id {msg.robot_id!r}"
            )
        self._publisher.put(encode(msg))

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._publisher.undeclare()


class Bus:
    """One Zenoh session with flexserve's keys and codecs; closes every entity it declared."""

    def __init__(self, config: Mapping[str, Any] | str | Path | zenoh.Config):
        self.session = zenoh.open(zenoh_config(config))
        self._entities: list[Any] = []  # undeclared in reverse order on close
        self._closed = False

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare subscribers, queryables, tokens and publishers, then close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for entity in reversed(self._entities):
            try:
                if isinstance(entity, (Subscription, MessagePublisher)):
                    entity.close()
                else:
                    entity.undeclare()
            except zenoh.ZError:
                pass  # already undeclared by its owner; the session close below is what matters
        self._entities.clear()
        self.session.close()

    # ---- subscriber side -------------------------------------------------------------------

    def subscribe(
        self,
        robot_id: str | None,
        message_type: type[Message],
        *,
        newest_only: bool = False,
        capacity: int | None = None,
    ) -> Subscription:
        """Decoded ``message_type`` of one robot (``robot_id=None``: of every robot).

        newest_only: a RingChannel keeping the newest ``capacity`` (default 1) messages; older ones
        are dropped, so a slow consumer never backs up zenoh (viewers). Otherwise a FIFO of
        ``capacity`` (default 256) that loses nothing but, when full, blocks zenoh's delivery to
        this session (recorders: drain it promptly).
        """
        suffix = STREAM_KEYS.get(message_type)
        if suffix is None:
            raise ValueError(
                f"message_type = {message_type.__name__}: not a stream (one of {', '.join(t.__name__ for t in STREAM_KEYS)})"
            )
        size = (1 if newest_only else _FIFO_CAPACITY) if capacity is None else capacity
        if not (isinstance(size, int) and size >= 1):
            raise ValueError(f"capacity = {capacity!r}: must be an integer >= 1")
        key = keys.any_robot(suffix) if robot_id is None else keys.RobotKeys(robot_id).key(suffix)
        handler = zenoh.handlers.RingChannel(size) if newest_only else zenoh.handlers.FifoChannel(size)
        subscription = Subscription(self.session.declare_subscriber(key, handler), message_type)
        self._entities.append(subscription)
        return subscription

    def live_robots(self, timeout_s: float = 1.0) -> list[str]:
        """Robot ids of every daemon whose liveliness token is visible now (sorted)."""
        found = set()
        for reply in self.session.liveliness().get(keys.ALIVE_WILDCARD, timeout=timeout_s):
            if reply.ok is not None:
                try:
                    found.add(keys.robot_id_from_key(str(reply.ok.key_expr)))
                except ValueError:
                    continue  # a token that merely matches the wildcard
        return sorted(found)

    def _query(self, key: str, payload: bytes | None, expected: type[Message], timeout_s: float) -> Message:
        for reply in self.session.get(key, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                msg = decode(reply.ok.payload.to_bytes())
                if isinstance(msg, CommandReply) and expected is not CommandReply and not msg.ok:
                    raise RuntimeError(f"{key}: refused: {msg.message}")
                if type(msg) is not expected:
                    raise SchemaError(f"{key}: expected a {expected.__name__} reply, got {type(msg).__name__}")
                return msg
            raise RuntimeError(f"{key}: error reply: {reply.err.payload.to_bytes().decode(errors='replace')}")
        raise TimeoutError(
            f"{key}: no reply within {timeout_s} s (is the daemon running? see {keys.ALIVE_WILDCARD}; with access "
            "control on, commands need an operator identity)"
        )

    def command(self, robot_id: str, name: str, payload: Message | None = None, timeout_s: float = 2.0,
                force: bool = False) -> CommandReply:
        """Call ``flexserve/<robot_id>/@cmd/<name>`` (tare, reset, control; gains with a Gains payload).

        Without a message the query carries :func:`command_request` (a command is never sent empty);
        ``force`` overrides a guard (tare while in contact). TimeoutError when nothing answers: no such
        daemon, or access control dropped the query.
        """
        key = keys.RobotKeys(robot_id).command(name)
        body = command_request(name, force) if payload is None else encode(payload)
        return self._query(key, body, CommandReply, timeout_s)

    def get_config(self, robot_id: str, timeout_s: float = 2.0) -> ConfigSnapshot:
        """The daemon's effective configuration (its ``config`` queryable)."""
        return self._query(keys.RobotKeys(robot_id).config, None, ConfigSnapshot, timeout_s)

    # ---- daemon side -----------------------------------------------------------------------

    def publisher(
        self,
        robot_id: str,
        message_type: type[Message],
        *,
        congestion_control: zenoh.CongestionControl | None = None,
        priority: zenoh.Priority | None = None,
        express: bool | None = None,
    ) -> MessagePublisher:
        """A publisher of ``message_type`` on its stream key (QoS left to the caller, None = zenoh default)."""
        suffix = STREAM_KEYS.get(message_type)
        if suffix is None:
            raise ValueError(f"message_type = {message_type.__name__}: not a stream")
        publisher = self.session.declare_publisher(
            keys.RobotKeys(robot_id).key(suffix),
            encoding=_encoding(message_type),
            congestion_control=congestion_control,
            priority=priority,
            express=express,
        )
        wrapped = MessagePublisher(publisher, robot_id, message_type)
        self._entities.append(wrapped)
        return wrapped

    def declare_alive(self, robot_id: str) -> zenoh.LivelinessToken:
        """The daemon's liveliness token ``flexserve/<robot_id>/alive``."""
        token = self.session.liveliness().declare_token(keys.RobotKeys(robot_id).alive)
        self._entities.append(token)
        return token

    def serve(self, robot_id: str, suffix: str, handler: Callable[[bytes | None], Message]) -> zenoh.Queryable:
        """Answer queries on ``flexserve/<robot_id>/<suffix>`` (``config``); commands: :meth:`serve_command`.

        ``handler(payload)`` runs on zenoh's callback thread: keep it short (hand the work to the
        daemon loop). Any exception it raises (a SchemaError for a malformed payload, a ValueError
        for a refused value, or a bug) becomes ``CommandReply(ok=False, message=...)``: a bad query
        never kills the daemon and the caller always gets an answer.
        """
        if suffix.split("/")[0] in ("cmd", keys.COMMAND_CHUNK):
            raise ValueError(f"suffix = {suffix!r}: commands are declared with Bus.serve_command(robot_id, name, handler)")
        key = keys.RobotKeys(robot_id).key(suffix)
        return self._declare_queryable(robot_id, key, handler, lambda _query, _payload: None)

    def serve_command(self, robot_id: str, name: str, handler: Callable[[bytes], Message]) -> zenoh.Queryable:
        """Answer the command ``flexserve/<robot_id>/@cmd/<name>`` (``name`` in :data:`keys.COMMANDS`).

        ``handler(payload)`` runs only for a query that names this exact key (no ``*`` or ``**``:
        ``flexserve/ur5e/@cmd/*`` would otherwise reach every command) and carries a non-empty
        payload (the command's message, e.g. :class:`Gains`, or :func:`command_request`). Any other
        query gets ``CommandReply(ok=False)`` saying why, and the handler never sees it. Exceptions
        from the handler are answered as in :meth:`serve`.
        """
        key = keys.RobotKeys(robot_id).command(name)

        def refusal(query: zenoh.Query, payload: bytes | None) -> str | None:
            if str(query.key_expr) != key:
                return f"{key}: refused a query on {query.key_expr}: a command runs only when its exact key is named"
            if not payload:
                return f"{key}: refused an empty query: a command needs an explicit payload (its message or {command_request(name)!r})"
            return None

        return self._declare_queryable(robot_id, key, handler, refusal)

    def _declare_queryable(
        self,
        robot_id: str,
        key: str,
        handler: Callable[[bytes | None], Message],
        refusal: Callable[[zenoh.Query, bytes | None], str | None],
    ) -> zenoh.Queryable:
        def answer(query: zenoh.Query) -> None:
            payload = None if query.payload is None else query.payload.to_bytes()
            refused = refusal(query, payload)
            if refused is not None:
                reply: Message = CommandReply(robot_id=robot_id, stamp_ns=time.time_ns(), ok=False, message=refused)
            else:
                try:
                    reply = handler(payload)
                except Exception as error:  # noqa: BLE001 -- reported to the caller, see Bus.serve
                    text = str(error) if isinstance(error, ValueError) else f"{type(error).__name__}: {error}"
                    reply = CommandReply(robot_id=robot_id, stamp_ns=time.time_ns(), ok=False, message=text)
            query.reply(key, encode(reply), encoding=_encoding(type(reply)))

        queryable = self.session.declare_queryable(key, answer)
        self._entities.append(queryable)
        return queryable


def command_request(name: str, force: bool = False) -> bytes:
    """The explicit payload of a command that takes no message: UTF-8 JSON ``{"command": "<name>"}``,
    with ``"force": true`` added to override the command's guard (tare while in contact)."""
    if name not in keys.COMMANDS:
        raise ValueError(f"command = {name!r}: must be one of {', '.join(keys.COMMANDS)}")
    return json.dumps({"command": name} | ({"force": True} if force else {})).encode()
