"""``python -m fusion.cli`` (what ``torchrun ... -m fusion.cli train`` runs)."""

from fusion.cli.commands import app

app()
