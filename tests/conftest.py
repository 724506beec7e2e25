"""Shared fixtures: one Anny instance per test session, small synthetic captures."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch


def _torch_threads() -> int:
    """Torch's threads in this test process: up to 2, and under pytest-xdist each worker's share of
    the cores, since parallel workers that each take every core are slower than one alone."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    return max(1, min(2, (os.cpu_count() or 1) // workers))


torch.set_num_threads(_torch_threads())


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist's ``--dist loadgroup``, a module's tests run in one worker, so its
    module-scoped fixtures (real registrations, simulations) are built once, not once per worker;
    and all of tests/console in one, around its single demo (tests/console/conftest.py)."""
    if getattr(config.option, "dist", "no") != "loadgroup":
        return
    for item in items:
        path = item.path.relative_to(config.rootpath).as_posix()
        group = "tests/console" if path.startswith("tests/console/") else path
        item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(scope="session")
def anny():
    """The process-wide Anny model (built once; cached in $ANNY_CACHE_DIR)."""
    from pipeline.body import shared_anny

    return shared_anny()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
