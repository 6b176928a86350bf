"""The shared lazy loader of the C++ kernels (robodreamer.utils.native.LazyOps)."""

from __future__ import annotations

import threading
import warnings

import pytest

from robodreamer.utils.native import LazyOps


def test_builds_once_even_from_several_threads():
    calls = []

    def build():
        calls.append(1)
        return "ops"

    lazy = LazyOps(build, "ROBODREAMER_TEST_KERNEL", "test kernel unavailable")
    threads = [threading.Thread(target=lazy.get) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert lazy.get() == "ops" and lazy.status() == "ok" and lazy.error is None
    assert len(calls) == 1


def test_a_failed_build_warns_once_and_reports_its_reason():
    calls = []

    def build():
        calls.append(1)
        raise RuntimeError("compiler exploded\nerror: no g++ found")

    lazy = LazyOps(build, "ROBODREAMER_TEST_KERNEL", "test kernel unavailable; using the slow path")
    with pytest.warns(RuntimeWarning, match=r"robodreamer: test kernel unavailable; using the slow path \(RuntimeError: error: no g\+\+ found\)"):
        assert lazy.get() is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a second call neither rebuilds nor warns
        assert lazy.get() is None
    assert lazy.status() == "RuntimeError: error: no g++ found"
    assert len(calls) == 1


@pytest.mark.parametrize("value", ["0", "off", "False", "no"])
def test_the_switch_turns_the_kernel_off_without_building(monkeypatch, value):
    monkeypatch.setenv("ROBODREAMER_TEST_KERNEL", value)
    lazy = LazyOps(lambda: pytest.fail("built although switched off"), "ROBODREAMER_TEST_KERNEL", "x")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert lazy.get() is None
    assert lazy.status() == "disabled by ROBODREAMER_TEST_KERNEL"
