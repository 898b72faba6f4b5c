"""The verdict contract, as in ``docs/verdict-contract.md``: the fixed header (ctypes, byte for byte the Rust
``failrag_ipc::VerdictHeader``), the codes, the service names and the iceoryx2 settings of the verdict service.

Nothing here is generated: ``tests/tests/system/clients.rs`` checks it against the Rust definition on every CI run.
"""

import ctypes

#: ``VERDICT_LAYOUT_VERSION``: bumped on any change of the header's layout or meaning. Part of the type name.
LAYOUT_VERSION = 1
#: ``schema_version`` of the JSON body this client reads.
SCHEMA_VERSION = 1
#: iceoryx2 checks this name (and size and alignment) when a client opens the service.
HEADER_TYPE_NAME = "failrag::VerdictHeader/v1"
#: Header flag: no later revision of this window will follow.
FLAG_FINAL = 1
#: Header flag: nothing in memory matched the window (beyond the camera's open-set threshold); the retrieval names no
#: scenario, every object is ``unknown`` with sub-failure ``unmatched``, ``nearest_scenario`` is the nearest anyway.
FLAG_UNMATCHED = 2

STATUS = {0: "normal", 1: "anomalous", 2: "unknown"}
MODE = {0: "retrieval_only", 1: "vlm"}

#: iceoryx2 settings of ``failrag/<camera>/verdicts`` (``ipc/src/limits.rs``). Producer and consumers open the
#: service with the same values; iceoryx2 refuses an opener that asks for more than the service has.
MAX_PUBLISHERS = 1
MAX_SUBSCRIBERS = 8
MAX_NODES = 12
SUBSCRIBER_BUFFER = 16
SUBSCRIBER_BORROWED = 2
HISTORY = 4
#: The event service of the same name: notifiers, listeners, largest event id; id 2 = a verdict was published.
EVENT_MAX_NOTIFIERS = 2
EVENT_MAX_LISTENERS = 9
EVENT_ID_MAX_VALUE = 8
EVENT_VERDICT = 2


def verdict_service_name(camera: str) -> str:
    return f"failrag/{camera}/verdicts"


class IncompatibleAgent(Exception):
    """The agent speaks another version of the contract; nothing it sent was misread."""


def _fixed_str(n: int) -> type:
    return ctypes.c_uint8 * n


class VerdictHeader(ctypes.Structure):
    """``#[repr(C)]`` layout, little-endian (the machine's), 176 bytes, alignment 8."""

    _fields_ = [
        ("layout_version", ctypes.c_uint32),
        ("revision", ctypes.c_uint32),
        ("window_id", ctypes.c_uint64),
        ("window_start_wall_ns", ctypes.c_uint64),
        ("window_end_wall_ns", ctypes.c_uint64),
        ("nearest_distance", ctypes.c_float),
        ("overall_status", ctypes.c_uint32),
        ("mode", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("camera_id", _fixed_str(32)),
        ("operation", _fixed_str(32)),
        ("nearest_scenario", _fixed_str(64)),
    ]

    @staticmethod
    def type_name() -> str:
        return HEADER_TYPE_NAME


def fixed_str(field) -> str:
    """A NUL-padded UTF-8 field as text (invalid UTF-8 from a foreign writer is replaced, never trusted)."""
    raw = bytes(field)
    return raw.split(b"\0", 1)[0].decode("utf-8", errors="replace")


def decode_header(raw: bytes) -> VerdictHeader:
    """A header from raw bytes, after the version check."""
    if len(raw) != ctypes.sizeof(VerdictHeader):
        raise IncompatibleAgent(f"verdict header of {len(raw)} bytes, this client reads {ctypes.sizeof(VerdictHeader)}")
    header = VerdictHeader.from_buffer_copy(raw)
    check_header(header)
    return header


def check_header(header: VerdictHeader) -> None:
    if header.layout_version != LAYOUT_VERSION:
        raise IncompatibleAgent(
            f"verdict layout version {header.layout_version}, this client reads {LAYOUT_VERSION}: update the client"
        )
