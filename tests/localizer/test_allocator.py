"""The allocator tuning the g2s command applies: it takes effect on glibc, and the environment switch turns it off."""

import platform
import sys

import pytest

from localizer.allocator import ENV_SWITCH, keep_freed_memory, tune_from_environment


def test_the_environment_switch_turns_the_tuning_off(monkeypatch):
    monkeypatch.setenv(ENV_SWITCH, "0")
    assert tune_from_environment() is False


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_the_tuning_takes_effect_on_glibc(monkeypatch):
    monkeypatch.delenv(ENV_SWITCH, raising=False)
    assert keep_freed_memory() is True
    assert tune_from_environment() is True
