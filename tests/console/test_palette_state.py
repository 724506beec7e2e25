"""The fixed colours, and parsing the service's JSON into the console's state values."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from console import palette
from console.state import (
    AuditEntry,
    ConsoleError,
    JobStatus,
    RegistrationQuality,
    SessionStatus,
    TargetState,
)
from pipeline.body import PART_NAMES


def test_every_part_has_its_own_colour_and_unlabelled_points_are_grey():
    assert set(palette.PART_COLORS) == set(PART_NAMES)
    colours = [palette.PART_COLORS[p] for p in PART_NAMES]
    assert len(set(colours)) == len(colours)
    assert palette.UNLABELLED not in colours
    labels = np.array([-1, *range(len(PART_NAMES)), len(PART_NAMES), 99])
    c = palette.part_colors(labels)
    assert c.dtype == np.uint8 and c.shape == (len(labels), 3)
    for i, part in enumerate(PART_NAMES):
        assert tuple(c[i + 1]) == palette.PART_COLORS[part]
    for row in (c[0], c[-2], c[-1]):
        assert tuple(row) == palette.UNLABELLED


def test_state_colours_are_distinct_and_unknown_states_grey():
    states = [palette.state_color(s) for s in ("proposed", "approved", "rejected")]
    assert len(set(states)) == 3
    assert palette.state_color("nonsense") == palette.UNLABELLED
    assert palette.hex_color((245, 166, 35)) == "#f5a623"


def test_the_pages_legend_shows_the_scenes_colours():
    """The legend over the scene (static/index.html) names the colours the scene draws with."""
    page = (Path(__file__).resolve().parents[2] / "static" / "index.html").read_text()
    legend = dict(
        (name, colour) for colour, name in re.findall(r'<i style="background:(#[0-9a-f]{6})"></i>(\w+)', page)
    )
    expected = {**{s: palette.hex_color(palette.state_color(s)) for s in ("proposed", "approved", "rejected")}}
    expected.update(bone=palette.hex_color(palette.BONE), cartilage=palette.hex_color(palette.CARTILAGE))
    expected["marker"] = palette.hex_color(palette.MARKER)
    assert legend == expected


POSE = np.eye(4).tolist()
ADJUSTED = [[1, 0, 0, 0.01], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]


def test_a_target_entry_of_the_service_parses_with_its_approval():
    entry = {
        "plane": "plax",
        "state": "approved",
        "T_world_probe": POSE,
        "landmark": "ics3",
        "rule": "left sternal border",
        "on_surface": True,
        "approval": {
            "approval_id": "a1",
            "T_world_probe": ADJUSTED,
            "adjusted": True,
            "acked_at": 12.5,
            "active": True,
        },
    }
    t = TargetState.from_json(entry)
    assert (t.plane, t.state, t.approval_id, t.adjusted, t.acknowledged) == ("plax", "approved", "a1", True, True)
    np.testing.assert_allclose(t.pose, ADJUSTED), "an approved target is drawn at its approved pose"
    np.testing.assert_allclose(t.proposal, POSE)
    assert t.rule == "left sternal border"


def test_a_proposed_target_ignores_stale_approval_fields_and_is_drawn_at_its_proposal():
    t = TargetState.from_json({"plane": "a4c", "state": "proposed", "T_world_probe": POSE, "approval": None})
    assert t.approved_pose is None and not t.acknowledged
    np.testing.assert_allclose(t.pose, POSE)
    r = TargetState.from_json(
        {
            "plane": "a4c",
            "state": "rejected",
            "T_world_probe": POSE,
            "approval": {"approval_id": "old", "T_world_probe": ADJUSTED},
        }
    )
    assert r.approved_pose is None and r.approval_id is None


@pytest.mark.parametrize(
    "entry, message",
    [
        ({"state": "proposed", "T_world_probe": POSE}, "plane"),
        ({"plane": "plax", "state": "maybe", "T_world_probe": POSE}, "unknown state"),
        ({"plane": "plax", "T_world_probe": [[1, 0], [0, 1]]}, "4x4"),
        ({"plane": "plax", "T_world_probe": [["a"] * 4] * 4}, "numeric"),
        # A pose the service would never send: the console refuses to draw it rather than draw it skewed.
        ({"plane": "plax", "T_world_probe": np.diag([2.0, 1, 1, 1]).tolist()}, "not a rigid transform"),
        (
            {
                "plane": "plax",
                "state": "approved",
                "T_world_probe": POSE,
                "approval": {"approval_id": "a1", "T_world_probe": np.diag([-1.0, 1, 1, 1]).tolist()},
            },
            "approval T_world_probe: not a rigid transform",
        ),
    ],
)
def test_malformed_targets_are_reported(entry, message):
    with pytest.raises(ConsoleError, match=message):
        TargetState.from_json(entry)


def test_a_session_document_parses():
    doc = {
        "id": "s1",
        "label": "bed 3",
        "captures": [{"id": "c1", "simulation": True}],
        "jobs": [
            {
                "job_id": "j1",
                "kind": "registration",
                "state": "done",
                "fraction": 1.0,
                "result": {"registration_id": "r1", "targets": 14},
            },
            {"job_id": "j2", "kind": "registration", "state": "running", "stage": "fitting", "fraction": 0.4},
        ],
        "registrations": [{"id": "r1", "capture_id": "c1", "summary": {"posture": "supine"}}],
        "headset": {"connected": True},
        "video": {"fpv": {"fps": 9.5}, "ultrasound": {"fps": 10.0}},
    }
    s = SessionStatus.from_json(doc)
    assert s.simulation and s.headset_connected and s.latest_capture == "c1" and s.latest_registration == "r1"
    assert s.registration_captures == {"r1": "c1"} and s.video_fps == {"fpv": 9.5, "ultrasound": 10.0}
    assert s.jobs[0].registration_id == "r1" and not s.jobs[0].active
    assert s.latest_job == JobStatus("j2", "running", "fitting", 0.4) and s.latest_job.active
    assert AuditEntry.from_json({"time": 1.0, "actor": "expert", "action": "approve", "plane": "plax"}).plane == "plax"


def test_each_registration_of_a_session_carries_its_quality_check():
    low = {"ok": False, "assessed": True, "reasons": ["free-space violations: 12% (limit 3%)"], "support": "bed"}
    doc = {
        "id": "s1",
        "captures": [],
        "jobs": [],
        "registrations": [
            {"id": "r1", "capture_id": "c1", "summary": {}},  # a service without the check
            {"id": "r2", "capture_id": "c1", "summary": {}, "quality": low},
        ],
    }
    q = SessionStatus.from_json(doc).registration_qualities
    assert q["r1"] == RegistrationQuality() and q["r1"].ok and not q["r1"].assessed
    assert q["r2"].low_confidence and q["r2"].reasons == ("free-space violations: 12% (limit 3%)",)
    assert q["r2"].terms == {"support": "bed"}


@pytest.mark.parametrize(
    "raw, low, why",
    [
        ({"ok": True, "assessed": False, "reasons": []}, False, None),
        ({"ok": "false", "reasons": []}, True, "no true/false"),
        ("bad", True, "unreadable"),
    ],
)
def test_a_quality_verdict_the_console_cannot_read_is_low_confidence(raw, low, why):
    q = RegistrationQuality.from_json(raw)
    assert q.low_confidence is low
    assert why is None or any(why in r for r in q.reasons)


def test_a_headset_whose_heartbeat_stopped_reads_lost_not_merely_disconnected():
    lost = SessionStatus.from_json(
        {"id": "s1", "headset": {"connected": False, "connection_state": "lost", "lost_at": 1.0}}
    )
    never = SessionStatus.from_json({"id": "s1", "headset": {"connected": False, "connection_state": None}})
    up = SessionStatus.from_json({"id": "s1", "headset": {"connected": True, "connection_state": "connected"}})
    assert lost.headset_lost and not lost.headset_connected
    assert not never.headset_lost and not up.headset_lost
