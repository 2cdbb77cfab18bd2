"""Driver ``rig``: a real-time target over protocol v1 (docs/protocol.md), and its emulator.

* :mod:`.protocol` -- frames and messages (shared by both sides);
* :mod:`.client` -- the host: :class:`RigDriver`, :func:`ping` (timing runs over the link: :mod:`twomass.bench.link`);
* :mod:`.emulator` -- the target on the simulated rig: :class:`Emulator`, :func:`start_emulator`.
"""

from .client import RigDriver, parse_target, ping
from .emulator import (
           DEFAULT_PORT,
           Emulator,
           EmulatorHandle,
           parse_fault,
           start_emulator,
)
from .protocol import VERSION, ProtocolError

__all__ = [
           "DEFAULT_PORT",
           "VERSION",
           "Emulator",
           "EmulatorHandle",
           "ProtocolError",
           "RigDriver",
           "parse_fault",
           "parse_target",
           "ping",
           "start_emulator",
]
