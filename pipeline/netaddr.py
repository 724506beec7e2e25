"""Which listening addresses stay on this machine: the one test both the service and the console apply.

Why here: the service refuses open session creation beyond loopback (:mod:`backend.exposure`) and
the console refuses to serve viser, which checks no credential, beyond it (:mod:`console.server`).
The console may not import the service, and both import the pipeline, so the test lives in this
small standard-library module, written once.
"""

from __future__ import annotations

import ipaddress


def is_loopback(host: str) -> bool:
    """Whether ``host`` is a loopback address (a host name may resolve to any interface: not loopback)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


__all__ = ["is_loopback"]
