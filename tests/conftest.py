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
    # Marked whatever the options say: xdist's workers see ``dist`` as "no" (only the controller
    # knows it is loadgroup), and the mark does nothing without xdist.
    for item in items:
        _name_by_its_parameters(item)
        path = item.path.relative_to(config.rootpath).as_posix()
        group = "tests/console" if path.startswith("tests/console/") else path
        item.add_marker(pytest.mark.xdist_group(group))
    ids = [item.nodeid for item in items]
    if len(set(ids)) != len(ids):  # xdist schedules by node id: a duplicate would silently not run
        duplicates = sorted({i for i in ids if ids.count(i) > 1})
        raise pytest.UsageError(f"tests share a node id, so some would not run under xdist: {duplicates}")


def _name_by_its_parameters(item: pytest.Item) -> None:
    """Give a Schemathesis test (one per API operation, named ``test_…[GET /api/health]``) its own node id.

    Schemathesis 4 sets the legacy ``_nodeid`` attribute, which pytest 9 no longer reads, so all of
    them share the function's id. Uses pytest's own node-id parser (private, hence the guard).
    """
    parent, _, leaf = item.nodeid.rpartition("::")
    if not parent or leaf == item.name or "[" not in item.name:
        return
    from _pytest.nodeid import NodeId

    item._id = NodeId.parse(f"{parent}::{item.name}")


@pytest.fixture(scope="session")
def anny():
    """The process-wide Anny model (built once; cached in $ANNY_CACHE_DIR)."""
    from pipeline.body import shared_anny

    return shared_anny()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
