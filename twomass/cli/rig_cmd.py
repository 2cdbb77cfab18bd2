"""``twomass rig serve|ping``: the target emulator and a connectivity check (protocol: docs/protocol.md)."""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from pathlib import Path
from types import FrameType

import typer

from .common import Command, emit_json, fmt, state
from .common import say as _say

app = typer.Typer(no_args_is_help=True)


def _interrupt(signum: int, frame: FrameType | None) -> None:
    """SIGTERM ends ``serve`` like Ctrl-C."""
    raise KeyboardInterrupt


@app.command("serve", cls=Command)
def serve(
    host: str = typer.Option("127.0.0.1", "--host", metavar="HOST", help="Address to listen on (default loopback only)."),
    port: int = typer.Option(7700, "--port", metavar="PORT", help="TCP port (0: any free port; the chosen one is printed)."),
    realtime: bool = typer.Option(False, "--realtime", help="Pace the samples at Ts and count deadline misses."),
    config: list[Path] | None = typer.Option(None, "--config", "-c", metavar="FILE",
                                             help="The target's TOML (its [sim] truth, [rig] limits, [link]); repeatable."),
    fault: list[str] | None = typer.Option(None, "--fault", metavar="FAULT",
                                           help="Inject a fault once: drop-after=N, stall-after=N, corrupt-after=N, bad-version (repeatable)."),
    block_ms: float = typer.Option(10.0, "--block-ms", metavar="MS", help="Samples per SAMPLES frame, as a duration [ms]."),
    rt_priority: int = typer.Option(10, "--rt-priority", metavar="N",
                                    help="With --realtime: SCHED_FIFO priority to ask for (needs privileges; 0: normal scheduling)."),
    max_sessions: int | None = typer.Option(None, "--max-sessions", metavar="N", help="Exit after serving this many connections."),
    idle_exit: float | None = typer.Option(None, "--idle-exit", metavar="SECONDS", help="Exit after this many seconds without a connection."),
) -> None:
    """Run the target emulator: protocol v1 on HOST:PORT, plans run on the simulated rig.

    The first line printed is 'listening on HOST:PORT (...)'; one line follows per session event.
    Ctrl-C or SIGTERM stop it."""
    from ..config import load_config
    from ..drivers.rig.emulator import Emulator, parse_fault, realtime_scheduling
    from ..errors import InputError

    faults = [parse_fault(f) for f in fault or []]
    if not block_ms > 0:
        raise InputError(f"--block-ms must be > 0, got {block_ms:g}")
    if not 0 <= port <= 65535:
        raise InputError(f"--port must be in 0..65535, got {port}")
    if max_sessions is not None and max_sessions < 1:
        raise InputError(f"--max-sessions must be >= 1, got {max_sessions}")
    if idle_exit is not None and not idle_exit > 0:
        raise InputError(f"--idle-exit must be > 0 s, got {idle_exit:g}")
    cfg = load_config([*state.config_paths, *(config or [])])
    if not 0 <= rt_priority <= 99:
        raise InputError(f"--rt-priority must be in 0..99, got {rt_priority}")
    emu = Emulator(cfg, host=host, port=port, realtime=realtime, faults=faults, block_s=block_ms * 1e-3, log=_say,
                   rt_priority=rt_priority)
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warning: the emulator listens on {host}, beyond this machine", file=sys.stderr)
    emu.rt_priority = 0  # this thread serves: the scheduling is set here, to be printed first
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, _interrupt) if main else None
    try:
        with realtime_scheduling(rt_priority) if realtime and rt_priority else contextlib.nullcontext("normal") as sched:
            emu.scheduling = sched
            mode = f"realtime, scheduling {sched}" if realtime else "as fast as possible"
            extra = f", faults: {', '.join(f.spec for f in faults)}" if faults else ""
            _say(f"listening on {emu.target} (twomass rig emulator, protocol v1, {mode}, "
                 f"{emu.block_samples} samples per frame{extra})")
            emu.serve(max_sessions=max_sessions, idle_exit_s=idle_exit)
    except KeyboardInterrupt:
        _say("stopped")
    finally:
        if main:
            signal.signal(signal.SIGTERM, old)
        emu.close()


@app.command("ping", cls=Command)
def ping(
    target: str = typer.Option(..., "--target", metavar="HOST:PORT", help="The target."),
    count: int = typer.Option(3, "--count", metavar="N", help="Heartbeat round trips to time."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Check a target: protocol version, what it is, round-trip time."""
    from ..drivers.rig.client import ping as do_ping
    from .common import config

    res = do_ping(target, config(), count)
    if as_json:
        emit_json(res)
        return
    info = res["info"] if isinstance(res["info"], dict) else {}
    what = ", ".join(x for x in (info.get("software"), "simulated" if res["simulated"] else "hardware",
                                 "realtime" if res["realtime"] else "not paced") if x)
    _say(f"target {res['target']}: protocol v{res['protocol_version']}, {res['name']} ({what}), "
         f"Ts {fmt(res['Ts_s'] * 1e3)} ms, max frame {res['max_payload_bytes'] // (1 << 20)} MiB")
    _say(f"round trip: min {fmt(res['rtt_min_s'] * 1e3, 3)} ms, median {fmt(res['rtt_median_s'] * 1e3, 3)} ms, "
         f"max {fmt(res['rtt_max_s'] * 1e3, 3)} ms over {len(res['rtt_s'])}; connect + HELLO {fmt(res['connect_s'] * 1e3, 3)} ms")
