"""The shared lazy loader of the C++ kernels (robodreamer.utils.native.LazyOps): one build, its
check, the reason it is unavailable."""

from __future__ import annotations

import contextlib
import os
import threading
import time
import warnings

import pytest

from robodreamer.utils.native import LazyOps, build_directory, build_extension, cpu_isa_flags


def _build_from_threads(lazy: LazyOps, n: int = 8) -> None:
    """``n`` threads call ``lazy.get()`` at the same moment (a barrier releases them together)."""
    barrier = threading.Barrier(n)

    def call():
        barrier.wait()
        lazy.get()

    threads = [threading.Thread(target=call) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def _slow_counting_build(calls: list):
    def build():
        calls.append(1)
        time.sleep(0.05)  # a build takes time: the other threads arrive while it runs
        return "ops"

    return build


def test_builds_once_even_from_several_threads():
    calls = []
    lazy = LazyOps(_slow_counting_build(calls), "ROBODREAMER_TEST_KERNEL", "test kernel unavailable")
    _build_from_threads(lazy)
    assert lazy.get() == "ops" and lazy.status() == "ok" and lazy.error is None
    assert len(calls) == 1


def test_without_its_lock_the_loader_builds_several_times():
    """The test above can fail: the same threads against a loader whose lock does nothing build
    more than once."""
    calls = []
    lazy = LazyOps(_slow_counting_build(calls), "ROBODREAMER_TEST_KERNEL", "test kernel unavailable")
    lazy._lock = contextlib.nullcontext()
    _build_from_threads(lazy)
    assert lazy.get() == "ops"
    assert len(calls) > 1


def test_a_failed_build_warns_once_and_reports_its_reason():
    calls = []

    def build():
        calls.append(1)
        raise RuntimeError("compiler exploded\nerror: no g++ found")

    lazy = LazyOps(build, "ROBODREAMER_TEST_KERNEL", "test kernel unavailable; using the slow path")
    with pytest.warns(
        RuntimeWarning,
        match=r"robodreamer: test kernel unavailable; using the slow path \(RuntimeError: error: no g\+\+ found\)",
    ):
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


def test_the_check_sees_the_namespace_under_test_and_a_failed_check_disables_it():
    seen = []
    lazy = LazyOps(
        lambda: "ops", "ROBODREAMER_TEST_KERNEL", "test kernel unavailable", check=lambda: seen.append(lazy.get())
    )  # the check's objects fetch their ops through get
    assert lazy.get() == "ops" and seen == ["ops"]

    def wrong():
        assert lazy_bad.get() == "bad ops"
        raise RuntimeError("kernel failed its self-test")

    lazy_bad = LazyOps(lambda: "bad ops", "ROBODREAMER_TEST_KERNEL", "test kernel unavailable", check=wrong)
    with pytest.warns(RuntimeWarning, match=r"test kernel unavailable \(RuntimeError: kernel failed its self-test\)"):
        assert lazy_bad.get() is None
    assert lazy_bad.status() == "RuntimeError: kernel failed its self-test"


def test_other_threads_wait_for_the_checks_verdict():
    started, release, got = threading.Event(), threading.Event(), []

    def check():
        started.set()
        release.wait(5)
        raise RuntimeError("no")

    lazy = LazyOps(lambda: "ops", "ROBODREAMER_TEST_KERNEL", "test kernel unavailable", check=check)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        builder = threading.Thread(target=lazy.get)
        builder.start()
        started.wait(5)
        other = threading.Thread(target=lambda: got.append(lazy.get()))
        other.start()
        other.join(0.2)
        assert other.is_alive()  # not handed the namespace under test
        release.set()
        builder.join()
        other.join()
    assert got == [None]


def test_an_unavailable_prerequisite_is_recorded_without_a_second_warning():
    from robodreamer.utils.native import OpsUnavailable

    def build():
        raise OpsUnavailable("disabled by ROBODREAMER_BASE_KERNEL")

    lazy = LazyOps(build, "ROBODREAMER_TEST_KERNEL", "x", check=lambda: pytest.fail("checked without a namespace"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert lazy.get() is None
    assert lazy.status() == "disabled by ROBODREAMER_BASE_KERNEL"


class _FakeLoad:
    """torch.utils.cpp_extension.load as far as the build lock goes: it records its build folder and
    fails where torch would wait forever (its own lock file is there)."""

    def __init__(self):
        self.dirs = []

    def __call__(self, name, *, build_directory, **kwargs):
        if os.path.exists(os.path.join(build_directory, "lock")):
            raise AssertionError("torch would wait forever for this lock file")
        self.dirs.append(build_directory)


@pytest.fixture
def fake_build(tmp_path, monkeypatch):
    import torch.utils.cpp_extension as cpp

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "ext"))
    fake = _FakeLoad()
    monkeypatch.setattr(cpp, "load", fake)
    src = tmp_path / "a" / "op.cpp"
    src.parent.mkdir()
    src.write_text("// op\n")
    return fake, src


def test_a_build_killed_half_way_does_not_block_the_next_one(fake_build):
    """torch's lock file left by a killed build is removed (with a warning), not waited for."""
    fake, src = fake_build
    folder = build_directory(f"robodreamer_test_v1_{cpu_isa_flags()[0]}", [str(src)])
    open(os.path.join(folder, "lock"), "w").close()  # what a SIGKILL during the compile leaves
    with pytest.warns(RuntimeWarning, match="removed a stale build lock left by a killed build"):
        build_extension("robodreamer_test", 1, [str(src)], cflags=[])
    assert fake.dirs == [folder] and not os.path.exists(os.path.join(folder, "lock"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing stale the second time: no warning
        build_extension("robodreamer_test", 1, [str(src)], cflags=[])


def test_two_checkouts_build_in_their_own_folders(fake_build, tmp_path):
    fake, src = fake_build
    other = tmp_path / "b" / "op.cpp"
    other.parent.mkdir()
    other.write_text("// op\n")
    build_extension("robodreamer_test", 1, [str(src)], cflags=[])
    build_extension("robodreamer_test", 1, [str(other)], cflags=[])
    build_extension("robodreamer_test", 1, [str(src)], cflags=[])
    assert fake.dirs[0] == fake.dirs[2] != fake.dirs[1]
    assert all(d.startswith(str(tmp_path / "ext")) for d in fake.dirs)


def test_a_build_waits_for_a_live_one(fake_build):
    """While another build holds the folder's OS lock (a live process), a second one does not start,
    and does not take the live build's files for stale."""
    import fcntl

    fake, src = fake_build
    folder = build_directory(f"robodreamer_test_v1_{cpu_isa_flags()[0]}", [str(src)])
    with open(os.path.join(folder, ".robodreamer_build.flock"), "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # the live build
        t = threading.Thread(target=build_extension, args=("robodreamer_test", 1, [str(src)]), kwargs={"cflags": []})
        t.start()
        time.sleep(0.3)
        assert fake.dirs == [] and t.is_alive()  # still waiting for the live build
        fcntl.flock(held, fcntl.LOCK_UN)
    t.join(timeout=30)
    assert fake.dirs == [folder]
