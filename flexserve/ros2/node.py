"""The daemon as a ROS 2 node on its own Zenoh session, announced and published as rmw_zenoh_cpp does.

:class:`Ros2Node` declares, on the daemon's session: the node's liveliness token, one Zenoh
publisher and ``MP`` token per topic of :data:`flexserve.ros2.encode.TOPICS` (``/tf_static`` as an
advanced publisher with a one-sample cache, publisher detection and sample-miss heartbeats, which is
how rmw_zenoh serves RELIABLE + TRANSIENT_LOCAL to late joiners), and one complete queryable and ``SS`` token per
``std_srvs/srv/Trigger`` service. A service call runs ``on_trigger(name)``, the daemon's own command
path with its guards, on Zenoh's callback thread, and replies with the request's sequence number
and client GID. Publishing never blocks the daemon: every publisher drops under congestion
(rmw_zenoh does the same for KEEP_LAST). Malformed requests are answered with an error and counted.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh
import zenoh.ext

from flexserve.bus.schema import Status
from flexserve.core.step import EstimationStep, StepOutput
from flexserve.ros2 import keys, types
from flexserve.ros2.config import Ros2Config, node_name
from flexserve.ros2.encode import SERVICES, TOPICS, BlockEncoder, Topic

NODE_ID = 0  # rmw_zenoh numbers a context's node and entities from 0
MISS_HEARTBEAT_S = 0.5  # rmw_zenoh's sporadic heartbeat for RELIABLE + TRANSIENT_LOCAL publishers


@dataclass
class _Publisher:
    publisher: object  # zenoh.Publisher or zenoh.ext.AdvancedPublisher
    gid: bytes
    sequence: int = 0

    def put(self, payloads: list[bytes], source_ns: int) -> None:
        for payload in payloads:
            self.sequence += 1
            self.publisher.put(payload, attachment=keys.attachment(self.sequence, source_ns, self.gid))


class Ros2Node:
    """``<namespace>/<node>`` for robot ``robot_id``; feed it every block and status, :meth:`close` before the session."""

    def __init__(self, session: zenoh.Session, config: Ros2Config, robot_id: str, step: EstimationStep,
                 on_trigger: Callable[[str], tuple[bool, str]]) -> None:
        self.config = config
        self.name = node_name(robot_id)
        self.identity = keys.NodeIdentity(config.domain_id, str(session.zid()), NODE_ID, config.namespace, self.name)
        self.encoder = BlockEncoder(config, step)
        self._on_trigger = on_trigger
        self.malformed_requests = 0
        self.last_error = ""
        self._entities: list[object] = [session.liveliness().declare_token(self.identity.node_token())]
        self.tokens = [self.identity.node_token()]
        self.publishers: dict[str, _Publisher] = {}
        entity_id = NODE_ID
        for key, topic in TOPICS.items():
            entity_id += 1
            self.publishers[key] = self._publisher(session, entity_id, topic)
        self.services: dict[str, str] = {}  # name -> data key
        for name, service in SERVICES.items():
            entity_id += 1
            self._service(session, entity_id, name, service)
        self.publishers["tf_static"].put([self.encoder.static_transforms(time.time_ns())], time.time_ns())

    def fq_name(self, name: str) -> str:
        return keys.resolve(self.config.namespace, self.name, name)

    def _declare_token(self, session: zenoh.Session, token: str) -> None:
        self.tokens.append(token)
        self._entities.append(session.liveliness().declare_token(token))

    def _publisher(self, session: zenoh.Session, entity_id: int, topic: Topic) -> _Publisher:
        fq, dds, type_hash = self.fq_name(topic.name), types.dds_type_name(topic.type_name), types.type_hash(topic.type_name)
        key = keys.data_key(self.config.domain_id, fq, dds, type_hash)
        options = dict(congestion_control=zenoh.CongestionControl.DROP, reliability=zenoh.Reliability.RELIABLE)
        if topic.qos.durability == keys.Durability.TRANSIENT_LOCAL:
            publisher = zenoh.ext.declare_advanced_publisher(
                session, key, cache=zenoh.ext.CacheConfig(max_samples=topic.qos.depth), publisher_detection=True,
                sample_miss_detection=zenoh.ext.MissDetectionConfig(sporadic_heartbeat=MISS_HEARTBEAT_S), **options)
        else:
            publisher = session.declare_publisher(key, **options)
        self._entities.append(publisher)
        token = self.identity.entity_token(entity_id, keys.EntityKind.PUBLISHER, fq, dds, type_hash, topic.qos)
        self._declare_token(session, token)
        return _Publisher(publisher, keys.gid(token))

    def _service(self, session: zenoh.Session, entity_id: int, name: str, service: str) -> None:
        fq, dds, type_hash = self.fq_name(service), types.dds_type_name(types.TRIGGER), types.service_type_hash(types.TRIGGER)
        key = keys.data_key(self.config.domain_id, fq, dds, type_hash)
        self.services[name] = key
        self._entities.append(session.declare_queryable(key, lambda query: self._answer(name, key, query), complete=True))
        self._declare_token(session, self.identity.entity_token(entity_id, keys.EntityKind.SERVICE, fq, dds, type_hash, keys.DEFAULT_QOS))

    def _answer(self, name: str, key: str, query: zenoh.Query) -> None:
        """One Trigger call: run the daemon command, reply with the request's sequence number and client GID."""
        store = types.typestore()
        try:
            if query.attachment is None:
                raise ValueError("no rmw_zenoh attachment (sequence number, timestamp, client GID)")
            sequence, _stamp, client = keys.parse_attachment(query.attachment.to_bytes())
            store.deserialize_cdr(query.payload.to_bytes() if query.payload is not None else b"", f"{types.TRIGGER}_Request")
        except Exception as error:  # noqa: BLE001 - a bad request is answered and counted, never fatal
            self.malformed_requests += 1
            self.last_error = f"{self.services[name]}: malformed request: {error}"
            query.reply_err(self.last_error.encode())
            return
        try:
            ok, message = self._on_trigger(name)
        except Exception as error:  # noqa: BLE001 - reported to the caller
            ok, message = False, f"{name}: {type(error).__name__}: {error}"
        response = store.types[f"{types.TRIGGER}_Response"](success=bool(ok), message=str(message))
        payload = bytes(store.serialize_cdr(response, f"{types.TRIGGER}_Response"))
        query.reply(key, payload, attachment=keys.attachment(sequence, time.time_ns(), client))

    # --- the daemon's calls ----------------------------------------------------------------------
    def publish_block(self, step: StepOutput, sample_ns: np.ndarray, wrench_sensor: np.ndarray) -> None:
        """Everything one F/T block gives (call after the step, whether it tared or estimated)."""
        now = time.time_ns()
        for key, payloads in self.encoder.block(step, sample_ns, wrench_sensor).items():
            self.publishers[key].put(payloads, now)

    def publish_status(self, status: Status) -> None:
        """/diagnostics from the daemon's status message."""
        name = f"{self.config.namespace.rstrip('/')}/{self.name}: estimator"  # the node's path, as diagnostics name it
        self.publishers["diagnostics"].put([self.encoder.diagnostics(status, name)], time.time_ns())

    def close(self) -> None:
        """Undeclare tokens, queryables and publishers (newest first); the session stays open. Idempotent."""
        while self._entities:
            try:
                self._entities.pop().undeclare()
            except zenoh.ZError:
                pass  # already gone with its session
