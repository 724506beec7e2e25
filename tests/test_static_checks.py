"""The enforced style: ruff's lint and format, and mypy, all configured in pyproject.toml, pass on the repository.

Each tool runs as a subprocess of this interpreter (the venv's, where the ``test`` extra installs them) from the
repository root, so that it reads the project's configuration exactly as a developer's command line does; a
violation fails the test with the tool's own report. A missing tool fails too: skipping would let a CI job pass
without checking anything.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, check=False
    )


def _assert_clean(result: subprocess.CompletedProcess[str], fix: str) -> None:
    assert result.returncode == 0, f"{' '.join(result.args[2:])} failed ({fix}):\n{result.stdout}{result.stderr}"


def test_ruff_lint_passes():
    _assert_clean(_run("ruff", "check", "--no-fix", ".", timeout=120), "`ruff check --fix .` repairs some")


def test_ruff_format_is_applied():
    _assert_clean(_run("ruff", "format", "--check", "--diff", ".", timeout=120), "run `ruff format .`")


@pytest.mark.slow
def test_mypy_passes():
    # files, Python version and per-module settings come from [tool.mypy]; a cold run (no .mypy_cache) takes
    # minutes, a warm one seconds.
    _assert_clean(_run("mypy", timeout=540), "fix the types; see [tool.mypy] in pyproject.toml")
