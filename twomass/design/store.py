"""The design store: what the design stage computes, kept across processes (like the figure store).

A design is a pure function of its inputs, and costly: importing python-control and slycot takes over
a second, the H-infinity synthesis about one more, the stability checks and the feedforward a few
hundred milliseconds.  The store keeps, under the user's cache root (:mod:`twomass.cachestore`,
``designs/``, with the same rules as the figure store: checksums, atomic entries, an LRU bound, trusted
only if no one else can write it, one that cannot be written only costs time):

* ``controller``: a designed controller (:meth:`~twomass.design.controller.Controller.to_dict`),
  keyed by the plant and ``[design.fo]``, ``[design.hinf]`` (nothing else shapes it);
* ``verdict``: its check against ``[design]``'s specification, keyed by the model (plant, actuator,
  stroke), the protocol's delays, the specification and the controller;
* ``loop``: the loop's prediction at one delay (what every plan records), keyed by the model, the
  controller and the delay;
* ``feedforward``: the tracking protocol's flatness feedforward, keyed by the plant, the protocol
  and the sample time.

Every key also holds the versions of twomass, of the code that computes it (:data:`DESIGN_CODE`)
and of python-control, slycot, scipy and numpy: a changed library or design code is a new key.
A campaign or report whose designs are stored does not import the control toolbox at all.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from .. import __version__
from ..cachestore import CacheStore, code_digest, dist_version

__all__ = ["DESIGN_CODE", "DESIGN_PACKAGES", "STORE", "load_array", "load_json", "save_array", "save_json", "store_key"]

STORE = CacheStore("designs", 32 * 2**20, "design store", "designs are computed anew")
"""The design store (32 MB, least recently used entries first: a configuration's entries take about 1 MB)."""
DESIGN_CODE = ("design", "model", "experiments/signals.py", "paper.py")
"""The parts of the package whose source enters every key (what designs, analyses and feedforwards are computed by)."""
DESIGN_PACKAGES = ("control", "slycot", "scipy", "numpy")
"""The distributions whose versions enter every key."""
_VALUE_JSON, _VALUE_NPY = "value.json", "value.npy"


def store_key(kind: str, inputs: Mapping[str, Any]) -> str:
    """The key of an entry: sha256 over its kind, its ``inputs`` (as JSON), the code and the versions."""
    doc = {"kind": kind, "inputs": inputs, "twomass": __version__, "code": code_digest(*DESIGN_CODE),
           "versions": {p: dist_version(p) for p in DESIGN_PACKAGES}}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def load_json(kind: str, inputs: Mapping[str, Any]) -> Any | None:
    """The stored value of ``kind`` for ``inputs`` (JSON), or None."""
    files = STORE.get(store_key(kind, inputs))
    if files is None or _VALUE_JSON not in files:
        return None
    try:
        return json.loads(files[_VALUE_JSON])
    except ValueError:
        return None


def save_json(kind: str, inputs: Mapping[str, Any], value: Any) -> None:
    """Store ``value`` (JSON-ready; ``inf`` and ``nan`` allowed) as ``kind`` for ``inputs``."""
    STORE.put(store_key(kind, inputs), {_VALUE_JSON: json.dumps(value).encode()})  # its keys in their order, as made


def load_array(kind: str, inputs: Mapping[str, Any]) -> np.ndarray | None:
    """The stored array of ``kind`` for ``inputs`` (read-only), or None."""
    files = STORE.get(store_key(kind, inputs))
    if files is None or _VALUE_NPY not in files:
        return None
    try:
        a = np.load(io.BytesIO(files[_VALUE_NPY]), allow_pickle=False)
    except ValueError:
        return None
    a.flags.writeable = False
    return a


def save_array(kind: str, inputs: Mapping[str, Any], value: np.ndarray) -> None:
    """Store the array ``value`` (exact: ``.npy``) as ``kind`` for ``inputs``."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(value), allow_pickle=False)
    STORE.put(store_key(kind, inputs), {_VALUE_NPY: buf.getvalue()})
