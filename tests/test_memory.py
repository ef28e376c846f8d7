"""The malloc thresholds of the searches (milpreach.core.memory): when they are set and when not."""

from __future__ import annotations

import platform

import pytest

from milpreach.core import memory


@pytest.fixture
def fresh(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    # each test decides anew: the module keeps its first outcome for the process
    monkeypatch.setattr(memory, "_outcome", None)
    for name in ("MILPREACH_MALLOC", *memory._USER_SETTINGS):
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def test_the_opt_out_keeps_the_system_defaults(fresh: pytest.MonkeyPatch) -> None:
    fresh.setenv("MILPREACH_MALLOC", "system")
    assert memory.keep_freed_memory() == "skipped: MILPREACH_MALLOC=system"


@pytest.mark.parametrize("name", ["MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "GLIBC_TUNABLES"])
def test_the_users_own_malloc_settings_win(fresh: pytest.MonkeyPatch, name: str) -> None:
    fresh.setenv(name, "1048576")
    assert memory.keep_freed_memory() == f"skipped: the environment sets {name}"


def test_the_first_outcome_is_kept_for_the_process(fresh: pytest.MonkeyPatch) -> None:
    fresh.setenv("MILPREACH_MALLOC", "system")
    first = memory.keep_freed_memory()
    fresh.delenv("MILPREACH_MALLOC")
    assert memory.keep_freed_memory() == first


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_on_glibc_the_thresholds_are_set(fresh: pytest.MonkeyPatch) -> None:
    assert memory.keep_freed_memory() == "set"


def test_off_glibc_nothing_is_set(fresh: pytest.MonkeyPatch) -> None:
    fresh.setattr(memory.platform, "libc_ver", lambda: ("musl", "1.2"))
    assert memory.keep_freed_memory() == "skipped: not glibc"
