"""The ``g2s`` command: one typer app (``app``); each command is a thin wrapper over a function callable from Python."""

from fusion.cli.commands import app

__all__ = ["app"]
