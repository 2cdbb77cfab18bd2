"""Wire protocol v1 between the host (driver ``rig``) and a real-time target.

The normative description is ``docs/protocol.md``; this module is its
reference implementation and is shared by the host driver
(:mod:`twomass.drivers.rig.client`) and the target emulator
(:mod:`twomass.drivers.rig.emulator`).

Every frame is a 16-byte little-endian header followed by a payload::

    offset  size  field
    0       2     magic    b"TM"
    2       1     version  protocol version (1)
    3       1     type     message type (:class:`MsgType`)
    4       4     seq      frame counter of the sending side, 0, 1, 2, ... per connection
    8       4     length   payload length [bytes], at most the receiver's limit
    12      4     crc32    zlib CRC-32 of header bytes 0..11 followed by the payload
    16      ...   payload

:class:`FrameDecoder` turns a byte stream into frames and raises
:class:`ProtocolError` (and only that) on anything malformed; the message
classes encode and decode the payloads.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple, Self, TypeVar

import numpy as np

from ...design.controller import DiscreteController
from ...errors import DriverError
from ...experiments.plan import PLAN_FIELDS, ExperimentPlan, PlanField, check_problems
from ...status import RunStatus

__all__ = [
    "FLAG_DONE_STATS",
    "FLAG_REALTIME",
    "FLAG_SIMULATED",
    "HEADER_SIZE",
    "HOST_FLAG_DONE_STATS",
    "LOAD_LAYOUT",
    "LOAD_NAMES",
    "MAGIC",
    "MAX_DELAY_SAMPLES",
    "MAX_ORDER",
    "MAX_PAYLOAD",
    "MAX_SAMPLES",
    "ROLE_HOST",
    "ROLE_TARGET",
    "VERSION",
    "Abort",
    "Cause",
    "Done",
    "DoneStatus",
    "Error",
    "ErrorCode",
    "Frame",
    "FrameDecoder",
    "Heartbeat",
    "Hello",
    "Load",
    "Message",
    "MsgType",
    "ProtocolError",
    "Ready",
    "Samples",
    "Start",
    "Stop",
    "WireItem",
    "decode_message",
    "encode_frame",
    "encode_message",
    "load_layout",
    "load_names",
]

VERSION = 1
MAGIC = b"TM"
_HEAD = struct.Struct("<2sBBII")      # magic, version, type, seq, length (the CRC'd part)
_CRC = struct.Struct("<I")
HEADER_SIZE = _HEAD.size + _CRC.size  # 16 bytes
MAX_PAYLOAD = 32 * 1024 * 1024        # default payload limit [bytes]: a LOAD of ~280 s at 5 kHz
MAX_ORDER = 64                        # largest controller order a LOAD may carry
MAX_DELAY_SAMPLES = 1 << 20           # largest input delay [samples] (~210 s at 5 kHz)
MAX_SAMPLES = (1 << 31) - 1           # largest sample count / index

ROLE_HOST = 0
ROLE_TARGET = 1
FLAG_REALTIME = 0x01    # target HELLO flags: the target paces at Ts
FLAG_SIMULATED = 0x02   # target HELLO flags: the target is a simulation (x0 and seed are used)
FLAG_DONE_STATS = 0x04  # target HELLO flags: it appends DONE's statistics tail when the host asks (docs/protocol.md 8.1)
HOST_FLAG_DONE_STATS = 0x01  # host HELLO flags: the host asks for DONE's statistics tail


class MsgType(IntEnum):
    """Frame types (header byte 3)."""

    HELLO = 0x01
    LOAD = 0x02
    READY = 0x03
    START = 0x04
    SAMPLES = 0x05
    HEARTBEAT = 0x06
    STOP = 0x07
    ABORT = 0x08
    DONE = 0x09
    ERROR = 0x0A


class ErrorCode(IntEnum):
    """Codes of an ERROR frame."""

    BAD_FRAME = 1      # bad magic or CRC, sequence gap: the stream cannot be trusted, the sender closes
    BAD_VERSION = 2    # protocol version not spoken
    UNKNOWN_TYPE = 3   # a well-formed frame of an unknown type (ignored otherwise)
    TOO_LARGE = 4      # payload length over the receiver's limit
    BAD_STATE = 5      # a message not allowed in the current state
    BAD_PLAN = 6       # LOAD refused (inconsistent, non-finite, outside the target's limits, wrong Ts)
    BUSY = 7           # another host holds the target
    SILENCE = 8        # the host went silent for longer than the target's silence timeout
    INTERNAL = 9       # the target failed internally
    BAD_MESSAGE = 10   # payload does not match the layout of its type


class DoneStatus(IntEnum):
    """Final status carried by DONE: how the run ended, in the archive's words :class:`~twomass.status.RunStatus`.

    :meth:`of` and :meth:`run_status` are the one translation between the two.
    """

    COMPLETE = 0
    ABORTED = 1
    FAILED = 2

    @classmethod
    def of(cls, status: RunStatus) -> DoneStatus:
        """The code DONE carries for a run that ended with ``status``.

        Raises ``ValueError`` for ``RUNNING``: a run in progress sends no DONE.
        """
        try:
            return _DONE_STATUS[RunStatus(status)]
        except KeyError:
            raise ValueError(f"a run that is {status} has no DONE status") from None

    @classmethod
    def run_status(cls, code: int) -> RunStatus:
        """The archive's status for DONE's ``code``; a code this side does not know is ``FAILED``."""
        return next((s for s, c in _DONE_STATUS.items() if c == code), RunStatus.FAILED)


_DONE_STATUS: dict[RunStatus, DoneStatus] = {
    RunStatus.COMPLETE: DoneStatus.COMPLETE,
    RunStatus.ABORTED: DoneStatus.ABORTED,
    RunStatus.FAILED: DoneStatus.FAILED,
}


class Cause(IntEnum):
    """Why a run ended (DONE)."""

    COMPLETE = 0       # every sample of the plan was run
    WATCHDOG = 1       # stroke watchdog: y left [y_min, y_max]
    HOST_STOP = 2      # STOP from the host
    HOST_ABORT = 3     # ABORT from the host
    HOST_SILENCE = 4   # no byte from the host for the silence timeout
    PROTOCOL = 5       # a malformed or out-of-state frame from the host
    LINK_LOST = 6      # the host closed or reset the connection (never sent, recorded by the target)
    TARGET_FAULT = 7   # the target failed (or an injected fault fired)


class ProtocolError(DriverError):
    """Malformed input on the link; ``code`` is the :class:`ErrorCode` to answer with."""

    def __init__(self, message: str, code: ErrorCode = ErrorCode.BAD_FRAME) -> None:
        super().__init__(message)
        self.code = ErrorCode(code)
        self.frames: list[Frame] = []  # set by FrameDecoder.feed: the good frames before the bad one


# --------------------------------------------------------------------------
# framing


@dataclass(frozen=True)
class Frame:
    """One decoded frame: ``type`` (int, maybe unknown), sender's ``seq``, raw ``payload``."""

    type: int
    seq: int
    payload: bytes
    version: int = VERSION


def encode_frame(mtype: int, seq: int, payload: bytes = b"", version: int = VERSION) -> bytes:
    """Header + payload of one frame, CRC filled in.

    Parameters
    ----------
    mtype : int
        Message type (0..255).
    seq : int
        Sender's frame counter (taken modulo 2**32).
    payload : bytes
        Message body.
    version : int
        Protocol version written into the header (only tests and faults change it).
    """
    head = _HEAD.pack(MAGIC, version & 0xFF, mtype & 0xFF, seq & 0xFFFFFFFF, len(payload))
    crc = zlib.crc32(payload, zlib.crc32(head))
    return b"".join((head, _CRC.pack(crc), payload))


class FrameDecoder:
    """Streaming frame parser: ``feed(bytes)`` returns the frames completed so far.

    Checks, in this order and as soon as the bytes are there: magic, version,
    payload length against ``max_payload``, CRC-32, and (``check_seq``) that the
    sender's frame counter increases by one.  Any violation raises
    :class:`ProtocolError`; the decoder then stays failed (a byte stream cannot
    be resynchronised) and every later ``feed`` raises the same error.

    Parameters
    ----------
    max_payload : int
        Largest payload accepted [bytes].
    check_seq : bool
        Require ``seq`` = 0, 1, 2, ... (mod 2**32).
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD, check_seq: bool = True) -> None:
        self.max_payload = int(max_payload)
        self.check_seq = check_seq
        self._buf = bytearray()
        self._expect = 0
        self._error: ProtocolError | None = None
        self.frames = 0
        self.bytes = 0

    @property
    def failed(self) -> bool:
        return self._error is not None

    @property
    def pending(self) -> int:
        """Bytes received but not yet part of a complete frame."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add received bytes; return the frames they complete (possibly none).

        Raises
        ------
        ProtocolError
            On the first malformed frame; its ``frames`` attribute holds the
            good frames that preceded it in this call.
        """
        if self._error is not None:
            err = ProtocolError(str(self._error), self._error.code)
            raise err
        self._buf += data
        self.bytes += len(data)
        out: list[Frame] = []
        try:
            self._parse(out)
        except ProtocolError as exc:
            exc.frames = out
            self._error = exc
            self._buf = bytearray()
            raise
        return out

    def _parse(self, out: list[Frame]) -> None:
        buf = self._buf
        pos = 0
        while True:
            self._check_prefix(buf, pos)
            if len(buf) - pos < HEADER_SIZE:
                break
            _, version, mtype, seq, length = _HEAD.unpack_from(buf, pos)
            if length > self.max_payload:
                raise ProtocolError(f"frame of {length} bytes exceeds the limit of {self.max_payload} bytes", ErrorCode.TOO_LARGE)
            end = pos + HEADER_SIZE + length
            if len(buf) < end:
                break
            (crc,) = _CRC.unpack_from(buf, pos + _HEAD.size)
            payload = bytes(buf[pos + HEADER_SIZE:end])
            if zlib.crc32(payload, zlib.crc32(buf[pos:pos + _HEAD.size])) != crc:
                raise ProtocolError(f"corrupt frame (CRC mismatch) at frame {self.frames}", ErrorCode.BAD_FRAME)
            if self.check_seq and seq != self._expect:
                raise ProtocolError(f"frame sequence gap: expected {self._expect}, got {seq}", ErrorCode.BAD_FRAME)
            self._expect = (seq + 1) & 0xFFFFFFFF
            self.frames += 1
            out.append(Frame(type=mtype, seq=seq, payload=payload, version=version))
            pos = end
        if pos:
            del buf[:pos]

    @staticmethod
    def _check_prefix(buf: bytearray, pos: int) -> None:
        """Magic and version, checked on as many of the first 3 bytes as have arrived."""
        have = len(buf) - pos
        for i in range(min(have, 2)):
            if buf[pos + i] != MAGIC[i]:
                raise ProtocolError(f"not a twomass frame (bad magic byte 0x{buf[pos + i]:02x})", ErrorCode.BAD_FRAME)
        if have >= 3 and buf[pos + 2] != VERSION:
            raise ProtocolError(f"peer speaks protocol version {buf[pos + 2]}, this side speaks version {VERSION}",
                                ErrorCode.BAD_VERSION)


# --------------------------------------------------------------------------
# payload primitives


class _Reader:
    """Reads little-endian fields from a payload; short or over-long payloads raise ProtocolError."""

    def __init__(self, payload: bytes, what: str) -> None:
        self.mv = memoryview(payload)
        self.pos = 0
        self.what = what

    def _take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > len(self.mv):
            raise ProtocolError(f"{self.what}: payload too short ({len(self.mv)} bytes)", ErrorCode.BAD_MESSAGE)
        v = self.mv[self.pos:self.pos + n]
        self.pos += n
        return v

    def unpack(self, fmt: str) -> tuple:
        s = struct.Struct("<" + fmt)
        return s.unpack(self._take(s.size))

    def one(self, fmt: str) -> Any:
        return self.unpack(fmt)[0]

    def f64s(self, n: int) -> np.ndarray:
        return np.frombuffer(self._take(8 * n), dtype="<f8").astype(np.float64)

    def text(self) -> str:
        n = self.one("H")
        return bytes(self._take(n)).decode("utf-8", errors="replace")

    def end(self) -> None:
        if self.pos != len(self.mv):
            raise ProtocolError(f"{self.what}: {len(self.mv) - self.pos} unexpected trailing bytes", ErrorCode.BAD_MESSAGE)


def _text(s: str) -> bytes:
    """A string field: u16 byte length + UTF-8 (cut at 65535 bytes on a character boundary)."""
    b = s.encode("utf-8")
    if len(b) > 0xFFFF:
        b = b[:0xFFFF].decode("utf-8", errors="ignore").encode("utf-8")
    return struct.pack("<H", len(b)) + b


def _f64(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


# --------------------------------------------------------------------------
# messages


@dataclass(frozen=True)
class Hello:
    """HELLO, both directions: who speaks, which version, the receive limit, the target's Ts.

    ``flags``: a target's :data:`FLAG_REALTIME`, :data:`FLAG_SIMULATED`, :data:`FLAG_DONE_STATS`;
    a host's :data:`HOST_FLAG_DONE_STATS`.
    ``info`` is free text (the emulator sends a JSON object).
    """

    TYPE: ClassVar[MsgType] = MsgType.HELLO
    version: int = VERSION
    role: int = ROLE_HOST
    flags: int = 0
    max_payload: int = MAX_PAYLOAD
    Ts_s: float = 0.0
    name: str = ""
    info: str = ""

    def encode(self) -> bytes:
        return struct.pack("<HBBId", self.version, self.role, self.flags, self.max_payload, self.Ts_s) + _text(self.name) + _text(self.info)

    @classmethod
    def decode(cls, payload: bytes) -> Hello:
        r = _Reader(payload, "HELLO")
        version, role, flags, max_payload, Ts = r.unpack("HBBId")
        name, info = r.text(), r.text()
        r.end()
        return cls(version, role, flags, max_payload, Ts, name, info)


# --------------------------------------------------------------------------
# LOAD: the plan on the wire.  Its fields are the plan's as the plan declares them
# (twomass.experiments.plan.PLAN_FIELDS: dtype, unit, checks); the protocol adds their order and its own fields.

LOAD_NAMES: dict[str, tuple[str, ...]] = {
    # plan field -> the LOAD fields that carry it, where these are not just its own name:
    # protocol v1 calls the controller state ``xc0`` and sends the controller as its matrices
    "controller_x0": ("xc0",),
    "controller": ("A", "B", "C", "D"),
}

Shape = tuple[int | str, ...]
"""An array's shape; ``"nc"`` stands for the controller order, ``"N"`` for the number of samples."""


class WireItem(NamedTuple):
    """One LOAD field on the wire: its ``name``, numpy ``dtype`` (``"str"``: a string) and ``shape``."""

    name: str
    dtype: str
    shape: Shape

    def dims(self, nc: int, n: int) -> tuple[int, ...]:
        """The shape for a controller of order ``nc`` and a plan of ``n`` samples."""
        return tuple(nc if d == "nc" else n if d == "N" else int(d) for d in self.shape)

    def elements(self, nc: int, n: int) -> int:
        """Number of elements (1 for a scalar)."""
        return math.prod(self.dims(nc, n))


LOAD_LAYOUT: tuple[str | WireItem, ...] = (
    # docs/protocol.md, "LOAD", in wire order: a fixed part, the label, then the arrays.  A name is a LOAD
    # field that carries a plan field (dtype and shape from the plan table), a WireItem one of the protocol's own.
    "n_samples", "delay_samples",
    WireItem("nc", "<u4", ()),            # controller order (0: open loop), = xc0.size
    WireItem("flags", "<u4", ()),         # reserved, 0
    "seed", "Ts_s", "tau_s", "u_bias_V", "u_gain", "u_hold_V", "jitter_amplitude_V", "jitter_freq_rad_s", "jitter_phase_rad",
    "u_min_V", "u_max_V", "y_min_m", "y_max_m", "x0",
    WireItem("label", "str", ()),         # the plan's key, for logs
    WireItem("A", "<f8", ("nc", "nc")),   # the controller for inputs [r, y], row-major
    WireItem("B", "<f8", ("nc", 2)),
    WireItem("C", "<f8", (1, "nc")),
    WireItem("D", "<f8", (1, 2)),
    "xc0", "r_m", "u_ff_V", "d_V",
)
"""The layout of LOAD; :func:`load_layout` resolves it against the plan table."""

_LOAD_DEFAULTS: dict[str, Any] = {"flags": 0, "label": ""}  # what a Load holds unless given
_LOAD_SET = ("nc",)                                          # set from the others (nc = xc0.size), not given
_STRUCT_CODES = {"<u4": "I", "<u8": "Q", "<f8": "d"}
_PY_TYPES: dict[str, type] = {"<u4": int, "<u8": int, "<f8": float, "str": str}


def load_names(f: PlanField) -> tuple[str, ...]:
    """The LOAD fields that carry plan field ``f`` (none if it stays on the host)."""
    return LOAD_NAMES.get(f.name, (f.name,)) if f.wire else ()


def load_layout(fields: Sequence[PlanField] = PLAN_FIELDS, layout: Sequence[str | WireItem] = LOAD_LAYOUT) -> tuple[WireItem, ...]:
    """The fields of :class:`Load` in wire order with their dtype and shape (from ``fields`` or ``layout``).

    Raises
    ------
    TypeError
        If ``fields`` and ``layout`` disagree: a plan field marked ``wire`` that LOAD
        lacks (add it to :data:`LOAD_LAYOUT`, a protocol change, or mark it ``wire=False``), a LOAD field
        nothing describes, or a layout that is not fixed part, label, arrays.
    """
    carried = {name: f for f in fields for name in load_names(f)}
    declared = [it if isinstance(it, str) else it.name for it in layout]
    missing = sorted(set(carried) - set(declared))
    unknown = [it for it in layout if isinstance(it, str) and (it not in carried or carried[it].kind == "controller")]
    if missing or unknown:
        raise TypeError(f"LOAD and the plan table disagree: plan fields {missing} are not in LOAD, LOAD fields {unknown} have no description")
    items = tuple(it if isinstance(it, WireItem) else
                  WireItem(it, carried[it].dtype, (carried[it].size,) if carried[it].kind == "array" else ()) for it in layout)
    strings = [i for i, it in enumerate(items) if it.dtype == "str"]
    if len(strings) == 1:
        head, tail = items[:strings[0]], items[strings[0] + 1:]
        if (all(it.dtype in _STRUCT_CODES and all(isinstance(d, int) for d in it.shape) for it in head)
                and all(it.dtype == "<f8" and it.shape for it in tail)):
            return items
    raise TypeError("LOAD must be fixed-size fields (u32, u64, f64), one string (the label), then f64 arrays; "
                    f"got {[(it.name, it.dtype, it.shape) for it in items]}")


_LOAD_ITEMS = load_layout()
_LOAD_ITEM = {it.name: it for it in _LOAD_ITEMS}
_LOAD_INIT = frozenset(_LOAD_ITEM) - set(_LOAD_SET)
_LOAD_FIXED_ITEMS = _LOAD_ITEMS[:[it.dtype for it in _LOAD_ITEMS].index("str")]
_LOAD_ARRAYS = _LOAD_ITEMS[len(_LOAD_FIXED_ITEMS) + 1:]
_LOAD_FIXED = struct.Struct("<" + "".join(_STRUCT_CODES[it.dtype] * it.elements(0, 0) for it in _LOAD_FIXED_ITEMS))


def _load_arrays_size(nc: int, n: int) -> int:
    """Bytes of LOAD's arrays (all after the label) for a controller of order ``nc`` and ``n`` samples."""
    return 8 * sum(it.elements(nc, n) for it in _LOAD_ARRAYS)


_T = TypeVar("_T")


def _wire_fields(cls: type[_T]) -> type[_T]:
    """``cls`` made a frozen, keyword-only dataclass whose fields are the layout's (:func:`load_layout`), in wire order."""
    cls.__annotations__ = {it.name: np.ndarray if it.shape else _PY_TYPES[it.dtype] for it in _LOAD_ITEMS}
    for name, default in _LOAD_DEFAULTS.items():
        setattr(cls, name, default)
    for name in _LOAD_SET:
        setattr(cls, name, dataclasses.field(init=False))
    return dataclass(frozen=True, eq=False, kw_only=True)(cls)


def _matrices(c: DiscreteController | None) -> tuple[np.ndarray, ...]:
    """``A, B, C, D`` of ``c`` as float arrays; open loop (``None``): order 0, ``D = 0``."""
    if c is None:
        return np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((1, 0)), np.zeros((1, 2))
    return tuple(np.asarray(M, dtype=float) for M in (c.A, c.B, c.C, c.D))


@_wire_fields
class Load:
    """LOAD: everything a target needs to run one plan (see docs/protocol.md, "LOAD").

    Its fields are those of :data:`LOAD_LAYOUT`, in wire order (a fixed part, the label,
    then the arrays), and that is the layout of its payload.  Those that carry plan
    fields (all but ``nc``, ``flags``, ``label`` and the controller matrices ``A, B, C, D``)
    take their dtype, unit, meaning and checks from :data:`~twomass.experiments.plan.PLAN_FIELDS`;
    to a type checker they are ``Any``.  Construct it with keywords (``nc`` is set from ``xc0``,
    ``flags`` is 0 and ``label`` empty unless given), from a plan (:meth:`from_plan`) or
    from zeros (:meth:`zeros`).

    Arrays are float64; the controller has inputs ``[r, y]`` and order ``nc``
    (``nc = 0`` and ``D = 0``: open loop, the command is the feedforward).
    """

    TYPE: ClassVar[MsgType] = MsgType.LOAD

    if TYPE_CHECKING:  # the fields are made by @_wire_fields
        def __init__(self, **values: Any) -> None: ...

        def __getattr__(self, name: str) -> Any: ...

    def __post_init__(self) -> None:
        object.__setattr__(self, "nc", int(np.size(self.xc0)))

    @property
    def order(self) -> int:
        """Controller order ``nc``."""
        return int(self.xc0.size)

    @property
    def duration_s(self) -> float:
        """``n_samples Ts`` [s]."""
        return self.n_samples * self.Ts_s

    @staticmethod
    def size(n_samples: int, order: int, label: str = "") -> int:
        """Payload size [bytes] of a LOAD with ``n_samples`` and a controller of ``order``."""
        return _LOAD_FIXED.size + 2 + len(label.encode("utf-8")) + _load_arrays_size(order, n_samples)

    def shape_of(self, name: str) -> tuple[int, ...]:
        """The shape the layout gives field ``name`` for this message's order and length."""
        return _LOAD_ITEM[name].dims(self.order, self.n_samples)

    @classmethod
    def zeros(cls, n_samples: int, order: int, **values: Any) -> Load:
        """A LOAD of ``n_samples`` and a controller of ``order`` that is all zeros but for ``values``."""
        base: dict[str, Any] = {}
        for it in _LOAD_ITEMS:
            if it.name in _LOAD_INIT:
                zero = "" if it.dtype == "str" else 0.0 if it.dtype == "<f8" else 0
                base[it.name] = np.zeros(it.dims(order, n_samples)) if it.shape else zero
        return cls(**{**base, "n_samples": n_samples, **values})

    @classmethod
    def from_plan(cls, plan: ExperimentPlan) -> Load:
        """The LOAD of ``plan``: every plan field the protocol carries (:func:`load_names`), the label its key.

        Open loop (no controller) is a controller of order 0 with ``D = 0``.

        Raises
        ------
        ProtocolError
            (code BAD_PLAN) an integer outside its wire range (e.g. a negative seed).
        """
        values: dict[str, Any] = {"label": plan.key}
        for f in PLAN_FIELDS:
            names = load_names(f)
            if not names:
                continue
            v = f.value(plan)
            if f.kind == "controller":
                values.update(zip(names, _matrices(v), strict=True))
                continue
            if f.kind == "int" and not 0 <= v < 2 ** np.iinfo(f.dtype).bits:
                raise ProtocolError(f"the rig protocol carries {f.name} in [0, 2^{np.iinfo(f.dtype).bits}), got {v}", ErrorCode.BAD_PLAN)
            values[names[0]] = np.asarray(v, dtype=f.dtype) if f.kind == "array" else v
        return cls(**values)

    def plan_values(self) -> dict[str, Any]:
        """The plan fields this LOAD carries under a single LOAD field, by plan name (the controller: :meth:`controller`)."""
        return {f.name: getattr(self, names[0]) for f in PLAN_FIELDS if len(names := load_names(f)) == 1}

    def controller(self, name: str = "uploaded") -> DiscreteController | None:
        """The controller this LOAD carries, called ``name``; None for open loop (order 0 and ``D = 0``)."""
        if self.order == 0 and not np.any(self.D != 0.0):
            return None
        return DiscreteController(name, self.Ts_s, self.A, self.B, self.C, self.D)

    def encode(self) -> bytes:
        fixed: list[Any] = []
        for it in _LOAD_FIXED_ITEMS:
            v = getattr(self, it.name)
            fixed += map(float, v) if it.shape else [v]
        parts = [_LOAD_FIXED.pack(*fixed), _text(self.label)]
        parts += [_f64(np.reshape(getattr(self, it.name), -1)) for it in _LOAD_ARRAYS]
        return b"".join(parts)

    @classmethod
    def decode(cls, payload: bytes) -> Load:
        r = _Reader(payload, "LOAD")
        raw = iter(r.unpack(_LOAD_FIXED.format[1:]))
        v: dict[str, Any] = {}
        for it in _LOAD_FIXED_ITEMS:
            v[it.name] = np.array([next(raw) for _ in range(it.elements(0, 0))]) if it.shape else next(raw)
        n, nd, nc = v["n_samples"], v["delay_samples"], v["nc"]
        if not 1 <= n <= MAX_SAMPLES:
            raise ProtocolError(f"LOAD: n_samples = {n} outside [1, {MAX_SAMPLES}]", ErrorCode.BAD_PLAN)
        if nc > MAX_ORDER:
            raise ProtocolError(f"LOAD: controller order {nc} > {MAX_ORDER}", ErrorCode.BAD_PLAN)
        if nd > MAX_DELAY_SAMPLES:
            raise ProtocolError(f"LOAD: delay of {nd} samples > {MAX_DELAY_SAMPLES}", ErrorCode.BAD_PLAN)
        v["label"] = r.text()
        expect = r.pos + _load_arrays_size(nc, n)  # the label's byte count gives its size, whatever its bytes are
        if len(payload) != expect:
            raise ProtocolError(f"LOAD: {len(payload)} bytes, the layout for N = {n}, nc = {nc} needs {expect}", ErrorCode.BAD_MESSAGE)
        for it in _LOAD_ARRAYS:
            v[it.name] = r.f64s(it.elements(nc, n)).reshape(it.dims(nc, n))
        r.end()
        return cls(**{k: x for k, x in v.items() if k in _LOAD_INIT})

    def problems(self) -> list[str]:
        """What makes this plan unrunnable regardless of the target (empty: fine).

        Every float must be finite, ``flags`` 0, and the checks of the plan table must hold
        (``Ts_s > 0``, ``u_min_V < u_max_V``, ``y_min_m < y_max_m``, jitter amplitude and frequency ``>= 0``).
        """
        floats = [(it, getattr(self, it.name)) for it in _LOAD_ITEMS if it.dtype == "<f8"]
        out = [f"{it.name} is not finite" for it, v in floats if not it.shape and not math.isfinite(v)]
        out += [f"{it.name} has non-finite entries" for it, v in floats if it.shape and not np.all(np.isfinite(v))]
        if self.flags:
            out.append(f"unknown LOAD flags 0x{self.flags:08x}")
        return out + check_problems(self.plan_values())


@dataclass(frozen=True)
class _Fixed:
    """A message whose payload is its fields packed little-endian as ``FMT`` (no variable part)."""

    FMT: ClassVar[str] = ""

    def encode(self) -> bytes:
        return struct.pack("<" + self.FMT, *dataclasses.astuple(self))

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        r = _Reader(payload, cls.TYPE.name)  # type: ignore[attr-defined]
        v = r.unpack(cls.FMT)
        r.end()
        return cls(*v)


@dataclass(frozen=True)
class Ready(_Fixed):
    """READY: the target accepted the LOAD (echoes its size, delay, CRC-32 and the batch size it will stream)."""

    TYPE: ClassVar[MsgType] = MsgType.READY
    FMT: ClassVar[str] = "IIIId"
    n_samples: int
    delay_samples: int
    block_samples: int
    load_crc32: int
    duration_s: float


@dataclass(frozen=True)
class Start(_Fixed):
    """START: run the loaded plan now (``flags`` reserved, 0)."""

    TYPE: ClassVar[MsgType] = MsgType.START
    FMT: ClassVar[str] = "I"
    flags: int = 0


_SAMPLES_HEAD = struct.Struct("<II")


@dataclass(frozen=True, eq=False)
class Samples:
    """SAMPLES: samples ``k0 .. k0+n-1`` as four float64 columns r [m], y [m], u [V], d [V]."""

    TYPE: ClassVar[MsgType] = MsgType.SAMPLES
    k0: int
    r_m: np.ndarray
    y_m: np.ndarray
    u_V: np.ndarray
    d_V: np.ndarray

    def __len__(self) -> int:
        return int(self.y_m.size)

    def encode(self) -> bytes:
        n = self.y_m.size
        return b"".join((_SAMPLES_HEAD.pack(self.k0, n), _f64(self.r_m), _f64(self.y_m), _f64(self.u_V), _f64(self.d_V)))

    @classmethod
    def decode(cls, payload: bytes) -> Samples:
        if len(payload) < _SAMPLES_HEAD.size:
            raise ProtocolError("SAMPLES: payload too short", ErrorCode.BAD_MESSAGE)
        k0, n = _SAMPLES_HEAD.unpack_from(payload)
        if len(payload) != _SAMPLES_HEAD.size + 32 * n:
            raise ProtocolError(f"SAMPLES: {len(payload)} bytes do not hold {n} samples", ErrorCode.BAD_MESSAGE)
        cols = np.frombuffer(payload, dtype="<f8", offset=_SAMPLES_HEAD.size).reshape(4, n)
        return cls(k0, cols[0], cols[1], cols[2], cols[3])


@dataclass(frozen=True)
class Heartbeat(_Fixed):
    """HEARTBEAT: ``counter`` and the sender's clock ``t_s`` [s]; outside a run the target echoes it."""

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT
    FMT: ClassVar[str] = "Id"
    counter: int = 0
    t_s: float = 0.0


@dataclass(frozen=True)
class _Reason:
    reason: str = ""

    def encode(self) -> bytes:
        return _text(self.reason)

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        r = _Reader(payload, cls.TYPE.name)  # type: ignore[attr-defined]
        s = r.text()
        r.end()
        return cls(s)


@dataclass(frozen=True)
class Stop(_Reason):
    """STOP: end the run now (orderly); the target applies the safe output and answers DONE."""

    TYPE: ClassVar[MsgType] = MsgType.STOP


@dataclass(frozen=True)
class Abort(_Reason):
    """ABORT: end the run now (the host failed); the target applies the safe output and answers DONE."""

    TYPE: ClassVar[MsgType] = MsgType.ABORT


_DONE_FIXED = struct.Struct("<BBBBIIIddd")
_DONE_STATS = struct.Struct("<dII")  # the negotiated tail (docs/protocol.md 8.1): p99_lateness_s, late_samples, lateness_count


@dataclass(frozen=True)
class Done:
    """DONE: how the run ended (``status``: a :class:`DoneStatus`), the output now applied and the real-time statistics.

    ``p99_lateness_s``, ``late_samples`` (lateness values over Ts/2) and ``lateness_count`` are the optional
    statistics tail of docs/protocol.md section 8.1: all three or none (None: a DONE without the tail, the
    layout of section 3).  Only a host that asked for it (:data:`HOST_FLAG_DONE_STATS`) of a target that
    offers it (:data:`FLAG_DONE_STATS`) decodes it: :meth:`decode` with ``with_stats``.
    """

    TYPE: ClassVar[MsgType] = MsgType.DONE
    status: int
    cause: int
    safe_output: bool
    realtime: bool
    n_samples: int
    deadline_misses: int
    n_blocks: int
    output_V: float
    max_lateness_s: float
    elapsed_s: float
    reason: str = ""
    p99_lateness_s: float | None = None
    late_samples: int | None = None
    lateness_count: int | None = None

    def __post_init__(self) -> None:
        if len({v is None for v in self._stats()}) != 1:
            raise ValueError("DONE's statistics tail is p99_lateness_s, late_samples and lateness_count together, or none of them")

    def _stats(self) -> tuple[float | None, int | None, int | None]:
        return self.p99_lateness_s, self.late_samples, self.lateness_count

    @property
    def has_stats(self) -> bool:
        """This DONE carries the statistics tail."""
        return self.p99_lateness_s is not None

    def encode(self) -> bytes:
        out = _DONE_FIXED.pack(self.status, self.cause, int(self.safe_output), int(self.realtime), self.n_samples,
                               self.deadline_misses, self.n_blocks, self.output_V, self.max_lateness_s,
                               self.elapsed_s) + _text(self.reason)
        return out + _DONE_STATS.pack(*self._stats()) if self.has_stats else out

    @classmethod
    def decode(cls, payload: bytes, with_stats: bool = False) -> Done:
        """The DONE in ``payload``; ``with_stats``: it ends with the statistics tail (exactly 16 bytes more)."""
        r = _Reader(payload, "DONE")
        status, cause, safe, realtime, n, misses, blocks, output, lateness, elapsed = r.unpack(_DONE_FIXED.format[1:])
        reason = r.text()
        stats = r.unpack(_DONE_STATS.format[1:]) if with_stats else (None, None, None)
        r.end()
        return cls(status, cause, bool(safe), bool(realtime), n, misses, blocks, output, lateness, elapsed, reason, *stats)

    @property
    def run_status(self) -> RunStatus:
        """:attr:`status` in the archive's words (:meth:`DoneStatus.run_status`)."""
        return DoneStatus.run_status(self.status)

    @property
    def cause_name(self) -> str:
        try:
            return Cause(self.cause).name.lower()
        except ValueError:
            return f"cause-{self.cause}"


@dataclass(frozen=True)
class Error:
    """ERROR: ``code`` (:class:`ErrorCode`) and a one-line text."""

    TYPE: ClassVar[MsgType] = MsgType.ERROR
    code: int
    text: str = ""

    def encode(self) -> bytes:
        return struct.pack("<H", self.code) + _text(self.text)

    @classmethod
    def decode(cls, payload: bytes) -> Error:
        r = _Reader(payload, "ERROR")
        code = r.one("H")
        text = r.text()
        r.end()
        return cls(code, text)

    @property
    def code_name(self) -> str:
        try:
            return ErrorCode(self.code).name
        except ValueError:
            return f"code {self.code}"


Message = Hello | Load | Ready | Start | Samples | Heartbeat | Stop | Abort | Done | Error
_DECODERS: dict[int, Callable[[bytes], Any]] = {
    c.TYPE: c.decode for c in (Hello, Load, Ready, Start, Samples, Heartbeat, Stop, Abort, Done, Error)
}


def decode_message(frame: Frame, with_stats: bool = False) -> Message:
    """The message in ``frame``; :class:`ProtocolError` for unknown types or malformed payloads.

    ``with_stats``: a DONE carries the statistics tail (both HELLOs set ``DONE_STATS``, :meth:`Done.decode`).
    """
    dec = _DECODERS.get(frame.type)
    if dec is None:
        raise ProtocolError(f"unknown message type 0x{frame.type:02x}", ErrorCode.UNKNOWN_TYPE)
    try:
        return Done.decode(frame.payload, with_stats) if frame.type == MsgType.DONE else dec(frame.payload)
    except ProtocolError:
        raise
    except (struct.error, ValueError, OverflowError) as exc:  # defensive: layouts are checked above
        raise ProtocolError(f"{MsgType(frame.type).name}: {exc}", ErrorCode.BAD_MESSAGE) from None


def encode_message(msg: Message, seq: int) -> bytes:
    """One frame carrying ``msg``."""
    return encode_frame(msg.TYPE, seq, msg.encode())

