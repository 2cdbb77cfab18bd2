"""The live view: runs streamed to Foxglove over its WebSocket protocol while they execute.

``--live [HOST:]PORT`` starts a Foxglove WebSocket server (the ``foxglove-sdk``
package) that carries every run as the archive's MCAP does
(:mod:`twomass.record`): ``/samples``, one protobuf ``twomass.Sample`` per
sample logged at ``start + k * Ts``, and ``/run``, the JSON status of the run
(``running`` when it starts and about once a second while it runs, then
``complete``, ``aborted`` or ``failed``).  In Foxglove: Open connection ->
Foxglove WebSocket -> ``ws://127.0.0.1:8765``.  (The SDK's server names the
protocol ``foxglove.sdk.v1``: the protocol ``foxglove.websocket.v1`` renamed;
a client that offers only the old name is refused.)

The live view watches, it never holds a run up:

* nothing is encoded or logged while no client subscribes to a topic;
* the server keeps at most :data:`BACKLOG_MESSAGES` messages per client and
  drops the oldest for a client that reads too slowly (or not at all);
  :meth:`LiveServer.samples` hands messages to the server and returns;
* a run in real time -- the rig, or the twin with ``--realtime`` -- is
  streamed sample by sample (5000 a second); a run ahead of real time by more
  than :data:`REALTIME_SLACK_S` -- the twin unpaced, a 21 s run in a fraction
  of a second -- is previewed: every n-th sample, at most
  :data:`PREVIEW_RATE_HZ` of them a second of wall time (the archive has them
  all).  Handing one message to the server costs from 0.3 to tens of
  microseconds (more on a loaded machine, where it may wake the server's
  thread), which would double the time of an unpaced run (105 000 samples in
  0.1-0.2 s); as a preview, streaming costs it about a millisecond.

The SDK is imported only when a server starts: ``twomass run`` without
``--live`` does not load it.
"""

from .server import (
    BACKLOG_MESSAGES,
    DEFAULT_HOST,
    DEFAULT_PORT,
    PREVIEW_RATE_HZ,
    REALTIME_SLACK_S,
    STATUS_PERIOD_S,
    STOP_GRACE_S,
    LiveServer,
    live_observers,
    parse_live_address,
)

__all__ = [
    "BACKLOG_MESSAGES",
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "PREVIEW_RATE_HZ",
    "REALTIME_SLACK_S",
    "STATUS_PERIOD_S",
    "STOP_GRACE_S",
    "LiveServer",
    "live_observers",
    "parse_live_address",
]
