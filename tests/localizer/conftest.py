"""Fixtures shared by the localizer's tests."""

import pytest


@pytest.fixture(scope="session")
def tiny_town(tmp_path_factory):
    """A small synthetic town with one 24-frame drive (what ``g2s synth`` writes)."""
    from sequences.synthetic.synth import synthesize

    return synthesize(tmp_path_factory.mktemp("tiny") / "town", seed=77, frames=24, drives=1, town_size_m=400)
