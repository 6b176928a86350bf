"""Suite-wide pytest hooks.

``ROBODREAMER_REQUIRE_ALL_TESTS=1`` (set by ``.ci/run``, where every test extra is installed)
turns every skipped test into a failure that names the skip's reason: a missing test
dependency must not hide tests in CI. Locally, skips stay skips and ``scripts/test.sh``
lists their reasons (``-rs``).
"""

from __future__ import annotations

import os

import pytest

from robodreamer.utils.threads import torch_threads

REQUIRE_ALL_ENV = "ROBODREAMER_REQUIRE_ALL_TESTS"


def _skip_reason(report) -> str:
    if isinstance(report.longrepr, tuple):  # (path, line, "Skipped: reason")
        return str(report.longrepr[2]).removeprefix("Skipped: ")
    return str(report.longrepr)


def _fail_if_required(report) -> None:
    if os.environ.get(REQUIRE_ALL_ENV) == "1" and report.skipped and not hasattr(report, "wasxfail"):
        reason = _skip_reason(report)
        report.outcome = "failed"
        report.longrepr = f"skipped although {REQUIRE_ALL_ENV}=1 (every test extra should be installed): {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _fail_if_required(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    """A whole module skipped at import (``pytest.importorskip`` at module level) too."""
    outcome = yield
    _fail_if_required(outcome.get_result())


#: real retargeted G1 clips (walk, jog; mjlab npz at 50 Hz) for the real-motion tests: the folder
#: named by $ROBODREAMER_REAL_MOTION_DIR, else the project's development set beside the checkout
REAL_MOTION_ENV = "ROBODREAMER_REAL_MOTION_DIR"


@pytest.fixture(scope="module")
def real_motion_dir():
    from pathlib import Path

    path = Path(os.environ.get(REAL_MOTION_ENV) or Path(__file__).resolve().parents[2] / "shared" / "data" / "real_g1")
    if not sorted(path.glob("*.npz")):
        pytest.skip(f"no real motion clips in {path} (set {REAL_MOTION_ENV} to a folder of G1 npz clips)")
    return path


@pytest.fixture
def one_thread():
    """One torch intra-op thread for the test (on a shared 2-core machine a second one mostly spins)."""
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def one_thread_module():
    """:func:`one_thread` for a module-scoped fixture."""
    with torch_threads(1):
        yield
