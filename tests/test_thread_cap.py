"""URAVATAR_MAX_THREADS caps every step's and training run's torch threads (uravatar.thread_cap)."""

import pytest

from uravatar.thread_cap import MAX_THREADS_ENV, capped_threads


def test_the_cap_lowers_but_never_raises_the_requested_threads(monkeypatch):
    monkeypatch.delenv(MAX_THREADS_ENV, raising=False)
    assert capped_threads(4) == 4 and capped_threads(0) == 1
    monkeypatch.setenv(MAX_THREADS_ENV, "2")
    assert capped_threads(4) == 2 and capped_threads(1) == 1
    monkeypatch.setenv(MAX_THREADS_ENV, "0")
    assert capped_threads(3) == 1
    monkeypatch.setenv(MAX_THREADS_ENV, "two")
    with pytest.raises(ValueError, match="URAVATAR_MAX_THREADS='two'"):
        capped_threads(2)
