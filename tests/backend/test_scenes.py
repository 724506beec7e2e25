"""Scene tickets and the registry of scene ports (backend.scenes): one ticket opens one connection to
one session's scene, for a short time; a scene can only be registered on loopback."""

from __future__ import annotations

import pytest

from backend.scenes import (
    MAX_TICKETS_PER_SESSION,
    TICKET_PREFIX,
    SceneRegistry,
    SceneTickets,
    TicketRefused,
)


class Clock:
    """Monotonic seconds that a test moves forward."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_a_ticket_opens_its_sessions_scene_once():
    tickets = SceneTickets()
    t = tickets.issue("s1")
    assert t.startswith(TICKET_PREFIX) and len(t) > len(TICKET_PREFIX) + 40
    tickets.redeem("s1", t)
    with pytest.raises(TicketRefused, match="already used"):
        tickets.redeem("s1", t)


def test_another_sessions_ticket_is_refused_and_spent():
    tickets = SceneTickets()
    t = tickets.issue("s2")
    with pytest.raises(TicketRefused, match="another session"):
        tickets.redeem("s1", t)
    with pytest.raises(TicketRefused, match="already used"):
        tickets.redeem("s2", t)


@pytest.mark.parametrize("ticket", [None, "", "pipgscene_made-up", "pipg_an-expert-token-is-not-a-ticket"])
def test_no_ticket_or_an_unknown_one_is_refused(ticket):
    tickets = SceneTickets()
    tickets.issue("s1")
    with pytest.raises(TicketRefused):
        tickets.redeem("s1", ticket)


def test_a_ticket_expires():
    clock = Clock()
    tickets = SceneTickets(ttl_s=30.0, clock=clock)
    early, late = tickets.issue("s1"), tickets.issue("s1")
    clock.now += 29.9
    tickets.redeem("s1", early)
    clock.now += 0.2
    with pytest.raises(TicketRefused, match="expired"):
        tickets.redeem("s1", late)
    assert len(tickets) == 0, "expired tickets are dropped, not kept"


def test_unspent_tickets_are_bounded_per_session():
    tickets = SceneTickets()
    issued = [tickets.issue("s1") for _ in range(MAX_TICKETS_PER_SESSION + 3)]
    other = tickets.issue("s2")
    assert len(tickets) == MAX_TICKETS_PER_SESSION + 1
    with pytest.raises(TicketRefused):
        tickets.redeem("s1", issued[0])  # the oldest went first
    tickets.redeem("s1", issued[-1])
    tickets.redeem("s2", other)  # one session's tickets never push out another's


def test_the_registry_maps_sessions_to_loopback_ports():
    registry = SceneRegistry()
    assert registry.get("s1") is None
    endpoint = registry.register("s1", 8081)
    assert registry.get("s1") == endpoint and endpoint.ws_url == "ws://127.0.0.1:8081"
    assert registry.register("s1", 8082, "::1").http_url == "http://[::1]:8082"
    registry.unregister("s1")
    registry.unregister("s1")
    assert registry.get("s1") is None


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "10.0.0.5", "console.ward5.example"])
def test_a_scene_beyond_loopback_cannot_be_registered(host):
    with pytest.raises(ValueError, match="loopback"):
        SceneRegistry().register("s1", 8081, host)


@pytest.mark.parametrize("port", [0, -1, 65536])
def test_a_port_must_be_a_tcp_port(port):
    with pytest.raises(ValueError, match="TCP port"):
        SceneRegistry().register("s1", port)
