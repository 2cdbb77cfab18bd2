"""The live view: runs streamed to Foxglove over its WebSocket protocol while they execute.

``--live [HOST:]PORT`` starts a Foxglove WebSocket server (the ``foxglove-sdk``
package) that carries every run as the archive's MCAP does
(:mod:`twomass.record`): ``/samples``, one protobuf ``twomass.Sample`` per
sample logged at ``start + k * Ts``, and ``/run``, the JSON status of the run
(``running`` when it starts and about once a second while it runs, then
``complete``, ``aborted`` or ``failed``).  In Foxglove: Open connection ->
Foxglove WebSocket -> ``ws://127.0.0.1:8765``.

* Both names of the protocol are accepted: ``foxglove.sdk.v1`` (the SDK's,
  Foxglove's now) and ``foxglove.websocket.v1`` (``@foxglove/ws-protocol``,
  Lichtblick, Foxglove Studio), through a loopback front before the SDK's
  server (:mod:`twomass.live.front` says why and how).
* ``/run`` is latched: a client that subscribes gets the current status at
  once (the last run's final one between runs).  A late joiner misses the
  samples logged before it subscribed; the archive has them.
* ``--live-wait [SECONDS]`` holds each run's start until a client subscribes
  to ``/samples`` (:meth:`LiveServer.wait_for_viewer`, a
  :class:`~twomass.record.ViewerWait` the engine calls before the driver
  starts), or until the time runs out; then the run starts anyway, saying so.
* :func:`foxglove_layout` is a Foxglove layout for these topics
  (``twomass live layout > twomass.json``).

The live view watches, it never holds a run up (``--live-wait`` aside, which
holds a run before it starts):

* nothing is encoded or logged while no client subscribes to a topic;
* the server keeps at most :data:`BACKLOG_MESSAGES` messages per client and
  drops the oldest for a client that reads too slowly (or not at all);
  :meth:`LiveServer.samples` hands messages to the server and returns;
* the front never waits on a client: a client that takes nothing for
  :data:`~twomass.live.front.CLIENT_STALL_S` while data waits for it is
  dropped, what a client sends is read at a bounded rate, and stopping closes
  every connection within :data:`STOP_TIMEOUT_S` (a client that never reads
  once held the command for minutes after its run);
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

from .layout import foxglove_layout, layout_json
from .server import (
    BACKLOG_MESSAGES,
    DEFAULT_HOST,
    DEFAULT_PORT,
    PREVIEW_RATE_HZ,
    REALTIME_SLACK_S,
    STATUS_PERIOD_S,
    STOP_GRACE_S,
    STOP_TIMEOUT_S,
    LiveServer,
    check_live_wait,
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
    "STOP_TIMEOUT_S",
    "LiveServer",
    "check_live_wait",
    "foxglove_layout",
    "layout_json",
    "live_observers",
    "parse_live_address",
]
