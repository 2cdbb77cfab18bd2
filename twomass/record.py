"""The run record: what one run produces, whatever keeps it (the archive's MCAP, the live view).

A run is a sequence of *samples*, one per control period, and a *status* that
says which run it is and how it ends.  Both go out on the topics named here,
with the schemas defined here, so that a run watched live in Foxglove and the
same run opened later from its MCAP file look exactly alike:

* ``/samples``: one protobuf message ``twomass.Sample`` per sample, seven
  ``double`` fields in SI units (:data:`SAMPLE_FIELDS`).  A sample's log time is
  the run's start (UTC, ns) plus ``k * Ts``; ``t_s`` is kept as a field.  Every
  message carries all seven fields -- a value the driver cannot know, like the
  active-mass position on the rig, is NaN, which protobuf's ``double`` holds
  exactly -- so every message is 63 bytes and a batch of samples is encoded
  (and decoded) as one numpy structured array rather than message by message.
* ``/run``: one JSON message ``twomass.RunStatus`` when the run starts and one
  when it ends (:func:`status_message`).

Why protobuf and not JSON: a JSON number cannot be NaN (the JSON schema's
``"type": "number"`` is broken by ``null``), and the shortest decimal text of a
float64 is 18-24 bytes against 8.  Foxglove decodes both encodings natively.

:class:`RunObserver` is what the engine calls while a run executes, for
anything that watches a run besides the archive (the live view); an observer
that is also a :class:`ViewerWait` may hold a run's start for its viewer.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from functools import cache
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "SAMPLE_DTYPE",
    "SAMPLE_FIELDS",
    "SAMPLE_MESSAGE_BYTES",
    "SAMPLE_SCHEMA_ENCODING",
    "SAMPLE_SCHEMA_NAME",
    "SAMPLE_TOPIC",
    "STATUS_FIELDS",
    "STATUS_SCHEMA",
    "STATUS_SCHEMA_NAME",
    "STATUS_TOPIC",
    "RunObserver",
    "ViewerWait",
    "decode_samples",
    "encode_samples",
    "log_times_ns",
    "metadata_strings",
    "metadata_values",
    "sample_schema",
    "status_message",
]

SAMPLE_TOPIC = "/samples"
SAMPLE_SCHEMA_NAME = "twomass.Sample"
SAMPLE_SCHEMA_ENCODING = "protobuf"
# message field -> meaning; every field is a double in SI units named by its suffix; the order is the field number
SAMPLE_FIELDS = {
    "t_s": "time since the start of the run [s]",
    "r_m": "reference [m]",
    "y_m": "measured load position [m]",
    "u_V": "command after the limits [V]",
    "u_ff_V": "feedforward in model volts [V]",
    "d_V": "input disturbance [V]",
    "x1_m": "active-mass position [m] (NaN where the driver cannot know it)",
}
_WIRE_FIXED64 = 1
SAMPLE_DTYPE = np.dtype([(part, "u1" if part.startswith("tag_") else "<f8")
                         for name in SAMPLE_FIELDS for part in (f"tag_{name}", name)])
"""One ``twomass.Sample`` message as protobuf puts it on the wire: per field a one-byte tag
(field number << 3 | fixed64) and the value's eight little-endian bytes."""
SAMPLE_MESSAGE_BYTES = SAMPLE_DTYPE.itemsize
_TAGS = {name: (i << 3) | _WIRE_FIXED64 for i, name in enumerate(SAMPLE_FIELDS, start=1)}

STATUS_TOPIC = "/run"
STATUS_SCHEMA_NAME = "twomass.RunStatus"
STATUS_FIELDS = {
    "run_id": ("string", "the run's id in the archive"),
    "protocol": ("string", "tracking or disturbance (or an identification experiment)"),
    "controller": ("string", "the controller's name"),
    "delay_factor": ("number", "added delay over the nominal delay tau_n [-]"),
    "tau_s": ("number", "the loop's delay [s]"),
    "repetition": ("integer", "repetition, from 1"),
    "status": ("string", "running, then complete, aborted or failed"),
    "reason": ("string", "why the run was aborted or failed"),
    "samples": ("integer", "samples recorded so far"),
}
STATUS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": STATUS_SCHEMA_NAME,
    "type": "object",
    "properties": {k: {"type": t, "description": d} for k, (t, d) in STATUS_FIELDS.items()},
    "required": ["run_id", "status"],
}


@cache
def sample_schema() -> bytes:
    """The ``twomass.Sample`` schema as MCAP and Foxglove want it: a serialized ``FileDescriptorSet``."""
    from google.protobuf import descriptor_pb2

    fd = descriptor_pb2.FileDescriptorProto(name="twomass/sample.proto", package="twomass", syntax="proto3")
    msg = fd.message_type.add(name="Sample")
    for i, name in enumerate(SAMPLE_FIELDS, start=1):
        msg.field.add(name=name, number=i, type=descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
                      label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL, json_name=name)
    return descriptor_pb2.FileDescriptorSet(file=[fd]).SerializeToString()


def encode_samples(cols: Mapping[str, np.ndarray]) -> np.ndarray:
    """Samples as protobuf ``twomass.Sample`` messages, one row of :data:`SAMPLE_DTYPE` each.

    Parameters
    ----------
    cols : mapping
        The arrays of :data:`SAMPLE_FIELDS`, all of one length; a missing field is NaN.

    Returns
    -------
    numpy.ndarray
        Structured, :data:`SAMPLE_DTYPE`; ``out[i].tobytes()`` is message ``i``.
    """
    n = len(cols["t_s"])
    out = np.empty(n, dtype=SAMPLE_DTYPE)
    for name, tag in _TAGS.items():
        out[f"tag_{name}"] = tag
        out[name] = cols.get(name, np.nan)
    return out


def decode_samples(data: bytes | memoryview | np.ndarray, count: int | None = None) -> dict[str, np.ndarray]:
    """The fields of concatenated ``twomass.Sample`` messages as written by :func:`encode_samples`.

    Raises
    ------
    ValueError
        If the bytes are not whole messages of that layout (a message written
        another way, such as one omitting a field, must be decoded by protobuf).
    """
    arr = data if isinstance(data, np.ndarray) else np.frombuffer(data, dtype=np.uint8)
    raw = arr.view(np.uint8).reshape(-1)
    if raw.size % SAMPLE_MESSAGE_BYTES or (count is not None and raw.size != count * SAMPLE_MESSAGE_BYTES):
        raise ValueError(f"{raw.size} bytes are not {count if count is not None else 'whole'} sample messages of {SAMPLE_MESSAGE_BYTES} bytes")
    rec = raw.view(SAMPLE_DTYPE)
    for name, tag in _TAGS.items():
        if not np.all(rec[f"tag_{name}"] == tag):
            raise ValueError(f"sample messages without the field '{name}' in its place")
    return {name: rec[name].astype(np.float64) for name in SAMPLE_FIELDS}


def log_times_ns(start_ns: int, k: np.ndarray, Ts_s: float) -> np.ndarray:
    """Log times of samples ``k`` [ns since the epoch, UTC]: the run's start plus ``k * Ts``.

    ``Ts`` is rounded to whole nanoseconds first, so that consecutive samples are
    exactly one period apart.
    """
    return np.int64(start_ns) + np.asarray(k, dtype=np.int64) * np.int64(round(Ts_s * 1e9))


def status_message(meta: Mapping[str, Any], status: str, reason: str = "", samples: int = 0) -> bytes:
    """One ``twomass.RunStatus`` message (JSON) for the run described by ``meta``."""
    doc: dict[str, Any] = {k: meta[k] for k in STATUS_FIELDS if k in meta}
    doc.update(status=str(status), reason=reason, samples=int(samples))
    for key, (kind, _) in STATUS_FIELDS.items():
        if kind == "number" and key in doc:
            v = float(doc[key])
            doc[key] = v if np.isfinite(v) else None
    return json.dumps(doc, allow_nan=False).encode()


METADATA_TYPES: dict[str, type] = {
    "delay_factor": float, "tau_s": float, "Ts_s": float, "eval_start_s": float, "eval_stop_s": float,
    "repetition": int, "seed": int, "samples": int,
    "parameters": dict, "plan": dict, "driver_info": dict, "driver_end": dict, "design_spec": dict,
}
"""The run metadata that is not text, by type; every other key holds a string."""


def metadata_strings(meta: Mapping[str, Any]) -> dict[str, str]:
    """The run's metadata as MCAP keeps it: plain strings.

    Text stays as it is (``tracking``, not ``"tracking"``), numbers are written in
    their shortest exact form (``0.9``, ``nan``), booleans as ``true``/``false``,
    and nested values (the parameters, the plan) as JSON.
    """
    out: dict[str, str] = {}
    for key, v in meta.items():
        if isinstance(v, str):
            out[key] = v
        elif isinstance(v, bool | np.bool_):
            out[key] = "true" if v else "false"
        elif isinstance(v, int | np.integer):
            out[key] = str(int(v))
        elif isinstance(v, float | np.floating):
            out[key] = repr(float(v))
        elif v is None:
            out[key] = ""
        else:
            out[key] = json.dumps(v, default=str)
    return out


def metadata_values(strings: Mapping[str, str]) -> dict[str, Any]:
    """The inverse of :func:`metadata_strings` for the keys of :data:`METADATA_TYPES`;
    other keys stay strings (JSON text of an object or list is decoded).

    Raises
    ------
    ValueError
        If a typed key does not hold a value of its type.
    """
    out: dict[str, Any] = {}
    for key, text in strings.items():
        kind = METADATA_TYPES.get(key)
        if kind is float:
            out[key] = float(text)
        elif kind is int:
            out[key] = int(text)
        elif kind is dict or (kind is None and text[:1] in ("{", "[")):
            try:
                out[key] = json.loads(text)
            except ValueError:
                if kind is dict:
                    raise
                out[key] = text
        else:
            out[key] = text
    return out


class RunObserver(Protocol):
    """Watches a run while the engine executes it (the live view); the archive is not one.

    The engine calls ``run_started`` once, ``samples`` per batch of samples as the
    driver hands them over, and ``run_finished`` once, also when the run ends
    early.  An observer must never block or raise into the run: a slow or absent
    viewer costs the viewer data, never the run.
    """

    def run_started(self, meta: Mapping[str, Any], start_ns: int) -> None:
        """A run begins: its metadata (run id, protocol, controller, delay, ...) and its start [ns, UTC]."""

    def samples(self, k: np.ndarray, cols: Mapping[str, np.ndarray], log_ns: np.ndarray) -> None:
        """Samples ``k`` with the fields of :data:`SAMPLE_FIELDS` and their log times [ns, UTC]."""

    def run_finished(self, status: str, reason: str, samples: int) -> None:
        """The run ended with ``status`` (complete, aborted, failed) after ``samples`` samples."""


@runtime_checkable
class ViewerWait(Protocol):
    """An observer that can hold a run's start until someone watches it (``--live-wait``).

    The engine calls ``wait_for_viewer`` once per run, before ``run_started``: the run is in the archive's
    making, its driver not started; once the wait ends the run starts (its recorded start is then).
    """

    def wait_for_viewer(self, run_id: str) -> bool:
        """Return once a viewer watches, or once the observer's own time limit has passed: True if it held the
        run at all.  Never raise into the run (Ctrl-C aside: it ends the run as aborted)."""
