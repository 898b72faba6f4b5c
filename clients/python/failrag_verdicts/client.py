"""Subscribe to a camera's verdicts and yield typed objects."""

import ctypes
import json
import time
from dataclasses import dataclass, field
from typing import Any, Dict, Iterator, List, Optional

import iceoryx2 as iox

from . import contract
from .contract import IncompatibleAgent, VerdictHeader


@dataclass
class ObjectVerdict:
    status: str
    sub_failure: str
    reason: str


@dataclass
class Verdict:
    """One received verdict: the header's summary and the whole JSON body."""

    window_id: int
    revision: int
    final: bool
    camera: str
    operation: str
    mode: str
    overall_status: str
    nearest_scenario: str
    nearest_distance: float
    objects: Dict[str, ObjectVerdict]
    #: Nothing in memory matched the window (``FLAG_UNMATCHED``; the body's ``retrieval.open_set`` says how far).
    unmatched: bool
    #: The JSON body as received (every field, including those this client does not model).
    body: Dict[str, Any] = field(repr=False)

    @property
    def vlm_state(self) -> Optional[str]:
        return (self.body.get("vlm") or {}).get("state")


def decode(header: VerdictHeader, payload: bytes) -> Verdict:
    """A verdict from a received header and body; raises ``IncompatibleAgent`` on another contract version and
    ``ValueError`` on a body that is not a verdict."""
    contract.check_header(header)
    body = json.loads(payload.decode("utf-8"))
    if not isinstance(body, dict):
        raise ValueError("verdict body is not a JSON object")
    if body.get("schema_version") != contract.SCHEMA_VERSION:
        raise IncompatibleAgent(
            f"verdict body schema version {body.get('schema_version')}, this client reads {contract.SCHEMA_VERSION}"
        )
    status = contract.STATUS.get(header.overall_status)
    mode = contract.MODE.get(header.mode)
    if status is None or mode is None:
        raise IncompatibleAgent(f"unknown status {header.overall_status} or mode {header.mode} code")
    objects = {
        name: ObjectVerdict(o["status"], o.get("sub_failure", ""), o.get("reason", ""))
        for name, o in body["objects"].items()
    }
    return Verdict(
        window_id=header.window_id,
        revision=header.revision,
        final=bool(header.flags & contract.FLAG_FINAL),
        camera=contract.fixed_str(header.camera_id),
        operation=contract.fixed_str(header.operation),
        mode=mode,
        overall_status=status,
        nearest_scenario=contract.fixed_str(header.nearest_scenario),
        nearest_distance=header.nearest_distance,
        objects=objects,
        unmatched=bool(header.flags & contract.FLAG_UNMATCHED),
        body=body,
    )


def ipc_config(prefix: Optional[str]) -> Any:
    """iceoryx2's config as the agent builds it: ``$FAILRAG_IPC_CONFIG`` if set, then the deployment's prefix."""
    import os

    path = os.environ.get("FAILRAG_IPC_CONFIG")
    config = iox.config.from_file(iox.FilePath.new(path)) if path else iox.config.default()
    if prefix:
        config.global_cfg.prefix = iox.FileName.new(prefix)
    return config


class VerdictSubscriber:
    """A subscriber of ``failrag/<camera>/verdicts`` and its event listener."""

    def __init__(self, camera: str, prefix: Optional[str] = None, history: int = 0):
        iox.set_log_level_from_env_or(iox.LogLevel.Warn)
        self.camera = camera
        self.node = (
            iox.NodeBuilder.new()
            .config(ipc_config(prefix))
            .signal_handling_mode(iox.SignalHandlingMode.Disabled)
            .create(iox.ServiceType.Ipc)
        )
        name = iox.ServiceName.new(contract.verdict_service_name(camera))
        try:
            self.service = (
                self.node.service_builder(name)
                .publish_subscribe(iox.Slice[ctypes.c_uint8])
                .user_header(VerdictHeader)
                .max_publishers(contract.MAX_PUBLISHERS)
                .max_subscribers(contract.MAX_SUBSCRIBERS)
                .max_nodes(contract.MAX_NODES)
                .subscriber_max_buffer_size(contract.SUBSCRIBER_BUFFER)
                .subscriber_max_borrowed_samples(contract.SUBSCRIBER_BORROWED)
                .history_size(contract.HISTORY)
                .enable_safe_overflow(True)
                .open_or_create()
            )
        except iox.PublishSubscribeOpenOrCreateError as e:
            # A service of another header type or size is an agent of another contract version.
            raise IncompatibleAgent(f"cannot open {contract.verdict_service_name(camera)}: {e}") from e
        self.events = (
            self.node.service_builder(name)
            .event()
            .max_notifiers(contract.EVENT_MAX_NOTIFIERS)
            .max_listeners(contract.EVENT_MAX_LISTENERS)
            .max_nodes(contract.MAX_NODES)
            .event_id_max_value(contract.EVENT_ID_MAX_VALUE)
            .open_or_create()
        )
        self.subscriber = (
            self.service.subscriber_builder()
            .buffer_size(contract.SUBSCRIBER_BUFFER)
            .history_request(min(history, contract.HISTORY))
            .create()
        )
        self.listener = self.events.listener_builder().create()

    def receive(self) -> Iterator[Verdict]:
        """Every verdict received so far (does not block)."""
        while True:
            sample = self.subscriber.receive()
            if sample is None:
                return
            header = sample.user_header().contents
            body = sample.payload()
            payload = bytes(body.as_memory_view()) if body.len() else b""
            try:
                yield decode(header, payload)
            finally:
                sample.delete()

    def verdicts(self, timeout: Optional[float] = None) -> Iterator[Verdict]:
        """Verdicts as they arrive; ends after ``timeout`` seconds if given."""
        until = None if timeout is None else time.monotonic() + timeout
        while until is None or time.monotonic() < until:
            yield from self.receive()
            self.listener.timed_wait(iox.Duration.from_millis(100))

    def close(self) -> None:
        for port in (self.subscriber, self.listener):
            port.delete()
