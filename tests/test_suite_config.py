"""The suite's own rules: under ROBODREAMER_REQUIRE_ALL_TESTS=1 a skipped test fails (CI)."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import REQUIRE_ALL_ENV

SAMPLE = """
import pytest

@pytest.mark.skipif(True, reason="frobnicator not installed")
def test_needs_an_extra():
    pass

def test_plain():
    pass
"""
MODULE_SKIP = """
import pytest

pytest.importorskip("frobnicator_module_that_does_not_exist", reason="frobnicator extra missing")

def test_never_collected():
    pass
"""


def _run(tmp_path, require: str | None, files: dict[str, str]):
    shutil.copy(Path(__file__).with_name("conftest.py"), tmp_path / "conftest.py")
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    env = {k: v for k, v in os.environ.items() if k != REQUIRE_ALL_ENV}
    if require is not None:
        env[REQUIRE_ALL_ENV] = require
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", str(tmp_path)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )


def test_skips_stay_skips_locally_and_list_their_reason(tmp_path):
    files = {"test_sample.py": SAMPLE, "test_module_skip.py": MODULE_SKIP}
    res = _run(tmp_path, None, files)
    assert res.returncode == 0, res.stdout
    assert "1 passed, 2 skipped" in res.stdout and "frobnicator not installed" in res.stdout
    assert "frobnicator extra missing" in res.stdout
    assert _run(tmp_path, "0", files).returncode == 0


def test_require_all_turns_a_skip_into_a_failure_with_its_reason(tmp_path):
    res = _run(tmp_path, "1", {"test_sample.py": SAMPLE})
    assert res.returncode == 1, res.stdout
    last = res.stdout.splitlines()[-1]
    assert "1 failed, 1 passed" in last or "1 passed, 1 error" in last, last
    assert f"skipped although {REQUIRE_ALL_ENV}=1" in res.stdout and "frobnicator not installed" in res.stdout


def test_require_all_fails_a_module_skipped_at_import(tmp_path):
    res = _run(tmp_path, "1", {"test_module_skip.py": MODULE_SKIP})
    assert res.returncode != 0 and "frobnicator extra missing" in res.stdout, res.stdout
    assert f"skipped although {REQUIRE_ALL_ENV}=1" in res.stdout
