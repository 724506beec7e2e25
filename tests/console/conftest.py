"""Console fixtures: one running demo (service + console + simulated headset) per test session,
its real registration, and throwaway viser servers."""

from __future__ import annotations

import contextlib
import io

import pytest


def pytest_collection_modifyitems(config, items):
    """Run the browser test before the console's other tests: it starts its own demo, and the
    shared ``demo`` fixture's would otherwise compete with it for the machine's two cores."""
    console = [i for i in items if "tests/console/" in str(i.path).replace("\\", "/")]
    if not console:
        return
    first = items.index(console[0])
    browser = [i for i in console if i.get_closest_marker("browser") is not None]
    rest = [i for i in items if i not in browser]
    items[:] = rest[:first] + browser + rest[first:]


@pytest.fixture(scope="session")
def demo():
    """``pipg demo`` in this process on free ports, after its first registration (tens of seconds).

    Tests that change decisions use distinct planes, so they do not depend on each other's order.
    """
    from backend.commands.demo import Demo, DemoConfig

    lines: list[str] = []
    d = Demo(DemoConfig(port=0, viser_port=0, preset="small"), out=lines.append)
    d.lines = lines
    d.start()
    try:
        d.wait_for_registration(600)
        yield d
    finally:
        d.stop()


@pytest.fixture(scope="session")
def registration(demo):
    """(RegistrationResult, Capture) of the demo's patient, as the console received them."""
    console = demo.console
    assert console.result is not None and console.capture is not None
    return console.result, console.capture


@pytest.fixture
def viser_server():
    """A fresh viser server on a free port (no banner)."""
    import viser

    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()
