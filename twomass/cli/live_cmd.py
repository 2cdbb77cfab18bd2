"""``twomass live layout``: the Foxglove layout of the live view (and of the run files), as a file to import."""

from __future__ import annotations

import sys

import typer

from .common import Command

app = typer.Typer(no_args_is_help=True)


@app.command("layout", cls=Command)
def layout() -> None:
    """Print a Foxglove layout for the runs on stdout: y and r, u and u_ff, d over time, and the /run status.

    Save it (twomass live layout > twomass-layout.json) and import it in Foxglove, Lichtblick
    or Foxglove Studio (Layouts -> Import from file); it shows a run watched with --live and a run
    file (runs/<run_id>.mcap) alike."""
    from ..live.layout import layout_json

    sys.stdout.write(layout_json())
    sys.stdout.flush()
