"""The ``g2s`` command: one typer app (``app``); each command is a thin wrapper over a function callable from Python."""

from fusion.cli.commands import app
from fusion.cli.map_command import MAP_HELP, map_app

app.add_typer(map_app, name="map", help=MAP_HELP)

__all__ = ["app"]
