"""The scan-plane rule table and the availability presets."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import PipgError
from pipeline.guidance import (
    AVAILABILITY_PRESETS,
    PLANES,
    POSTURES,
    PRESET_OMISSIONS,
    RULES,
    Aim,
    GuidanceError,
    ScanPlaneRule,
    marker_clock,
    marker_description,
    not_offered,
    planes_for,
)
from pipeline.guidance.rules import clock_position
from pipeline.postures import POSTURES as SHARED_POSTURES

DOCS = Path(__file__).resolve().parents[3] / "docs"
CONVENTIONS = DOCS / "conventions.md"


def test_rules_cover_the_convention_planes_in_order():
    text = CONVENTIONS.read_text()
    section = text.split("- Scan planes:")[1].split("\n\n")[0]
    names = tuple(re.findall(r"`([a-z0-9_]+)`", section))
    assert names == PLANES == tuple(RULES)


@pytest.mark.parametrize("plane", PLANES)
def test_every_rule_is_documented_and_well_formed(plane):
    r = RULES[plane]
    assert r.plane == plane
    assert r.title and r.description and r.source
    assert sum(w for _, w in r.landmarks) == pytest.approx(1.0)
    assert r.rotate_from is not None or r.marker_toward is not None
    assert set(r.postures) <= set(POSTURES)
    # Every posture is decided: offered, or not offered with a reason.
    excluded = dict(r.not_offered)
    assert set(r.postures) | set(excluded) == set(POSTURES) and not set(r.postures) & set(excluded)
    assert all(reason.strip() for reason in excluded.values())
    if r.rotate_from is not None:
        assert r.rotate_from in RULES and RULES[r.rotate_from].rotate_from is None


def test_guideline_anchors_are_encoded():
    plax, psax = RULES["plax"], RULES["psax"]
    assert all("left" in n and ("ics3" in n or "ics4" in n) for n, _ in plax.landmarks)
    assert plax.beam_toward == Aim(line="spine")
    x, y, z = plax.marker_toward.direction
    assert x < 0 and y > 0 and z == 0  # up and to the patient's right
    assert psax.rotate_from == "plax" and psax.rotation == pytest.approx(np.pi / 2) and psax.landmarks == plax.landmarks
    assert RULES["a4c"].landmarks == (("pmi", 1.0),) and RULES["a4c"].marker_toward.direction[0] > 0
    assert RULES["a4c"].beam_toward == Aim(landmark="right_acromion")
    sc4c = RULES["sc4c"]
    assert sc4c.landmarks == (("subxiphoid", 1.0),) and sc4c.beam_tilt == pytest.approx(np.deg2rad(75))
    assert sc4c.beam_toward == Aim(landmark="left_acromion")
    assert RULES["sc_ivc"].marker_toward == Aim(direction=(0.0, 1.0, 0.0))
    ssn = RULES["ssn"]
    assert ssn.landmarks == (("jugular_notch", 1.0),) and ssn.beam_toward == Aim(direction=(0.0, -1.0, 0.0))
    assert ssn.marker_toward == Aim(direction=(1.0, 1.0, 0.0))
    for p in PLANES:
        if p.startswith("lung_"):
            r = RULES[p]
            assert r.beam_toward is None and r.beam_tilt == 0.0 and r.marker_toward == Aim(direction=(0.0, 1.0, 0.0))
            side = "right" if p.startswith("lung_r") else "left"
            assert all(side in n for n, _ in r.landmarks)


def test_presets():
    assert {"paper", "all"} <= set(AVAILABILITY_PRESETS)
    assert planes_for("supine") == PLANES
    ll = planes_for("left_lateral")
    assert "a4c" not in ll and "lung_l_cpa" not in ll
    assert set(ll) == set(PLANES) - {"a4c", "lung_l_cpa"}
    assert planes_for("left_lateral", "all") == PLANES
    for preset, by_posture in AVAILABILITY_PRESETS.items():
        assert set(by_posture) == set(POSTURES)
        for posture, planes in by_posture.items():
            assert list(planes) == [p for p in PLANES if p in planes], (preset, posture)  # RULES order
    reach = AVAILABILITY_PRESETS["reachable"]
    assert "lung_l_lat" not in reach["left_lateral"] and "lung_r_lat" in reach["left_lateral"]
    assert "lung_r_lat" not in reach["right_lateral"] and "lung_l_lat" in reach["right_lateral"]


def test_guidance_knows_the_shared_postures():
    assert POSTURES == SHARED_POSTURES
    assert {"prone", "semi_recumbent", "seated", "standing"} <= set(POSTURES)


#: The availability decided per posture (docs/guidance.md, "Which planes each posture offers").
_CARDIAC = {"plax", "psax", "a4c"}
_SUBCOSTAL = {"sc4c", "sc_ivc"}
_ANTERIOR_LUNG = {"lung_r_ant_upper", "lung_r_ant_lower", "lung_l_ant_upper", "lung_l_ant_lower"}
_LATERAL_LUNG = {"lung_r_lat", "lung_l_lat", "lung_r_cpa", "lung_l_cpa"}


def test_new_postures_offer_what_the_guidelines_allow():
    everything = set(PLANES)
    for preset in AVAILABILITY_PRESETS:
        # Semi-recumbent (head of bed 30–60°): the supine set, subcostal and IVC included.
        assert set(planes_for("semi_recumbent", preset)) == everything == set(planes_for("supine", preset))
        # Seated / standing: parasternal, apical, suprasternal and every lung point; no subcostal window.
        for upright in ("seated", "standing"):
            assert set(planes_for(upright, preset)) == everything - _SUBCOSTAL, (preset, upright)
            assert set(not_offered(upright, preset)) == _SUBCOSTAL
        # Prone: no cardiac window and no anterior lung point (against the bed); the lateral and
        # costophrenic points stay reachable.
        assert set(planes_for("prone", preset)) == _LATERAL_LUNG, preset
    for plane in _CARDIAC | _SUBCOSTAL | {"ssn"}:
        assert "prone" not in RULES[plane].postures and "bed" in RULES[plane].why_not("prone"), plane
    assert "supine" in RULES["sc_ivc"].why_not("seated") and "supine" in RULES["sc_ivc"].why_not("standing")
    assert RULES["plax"].why_not("seated") is None and RULES["plax"].why_not("supine") is None


def test_not_offered_explains_every_plane_left_out():
    for preset in AVAILABILITY_PRESETS:
        for posture in POSTURES:
            offered, left_out = planes_for(posture, preset), not_offered(posture, preset)
            assert set(offered).isdisjoint(left_out) and set(offered) | set(left_out) == set(PLANES), (preset, posture)
            assert list(left_out) == [p for p in PLANES if p in left_out]  # RULES order
            assert all(isinstance(r, str) and len(r) > 20 for r in left_out.values()), (preset, posture)
            for plane, reason in left_out.items():
                own = RULES[plane].why_not(posture)
                by_preset = PRESET_OMISSIONS[preset][posture].get(plane)
                assert reason == (own if own is not None else f"preset {preset!r}: {by_preset}")
    assert "out of reach" in not_offered("left_lateral", "paper")["a4c"]
    assert "dependent" in not_offered("left_lateral", "reachable")["lung_l_lat"]
    assert not_offered("supine") == {} and not_offered("semi_recumbent", "all") == {}


def test_every_preset_decides_every_posture():
    assert set(PRESET_OMISSIONS) == set(AVAILABILITY_PRESETS)
    for preset, by_posture in PRESET_OMISSIONS.items():
        assert set(by_posture) == set(POSTURES), preset
        for posture, omitted in by_posture.items():
            assert all(posture in RULES[p].postures for p in omitted), (preset, posture)  # only what the rules offer
    # The paper has supine and left lateral only; elsewhere its preset is the rules' offer.
    for posture in ("prone", "semi_recumbent", "seated", "standing"):
        assert planes_for(posture, "paper") == planes_for(posture, "reachable") == planes_for(posture, "all")


@pytest.mark.parametrize("posture, preset, match", [("kneeling", "paper", "posture"), ("supine", "mine", "preset")])
def test_unknown_posture_or_preset(posture, preset, match):
    with pytest.raises(GuidanceError, match=match) as e:
        planes_for(posture, preset)
    assert isinstance(e.value, PipgError)
    with pytest.raises(GuidanceError, match=match):
        not_offered(posture, preset)


def test_every_valid_posture_answers_without_error():
    for posture in POSTURES:
        for preset in AVAILABILITY_PRESETS:
            assert isinstance(planes_for(posture, preset), tuple)


def test_aims_describe_themselves():
    assert Aim(direction=(0.0, 1.0, 0.0)).describe().startswith("at 12:00")
    assert Aim(direction=(1.0, 0.0, 0.0)).describe().startswith("at 3:00")
    assert Aim(direction=(-1.0, 1.0, 0.0)).describe().startswith("at 10:30")
    assert Aim(landmark="right_acromion").describe() == "toward the right shoulder (acromion)"
    assert Aim(line="spine").describe() == "toward the spine"


def test_malformed_rules_are_refused():
    base = RULES["plax"]
    kw = dict(
        plane="x",
        title="x",
        beam_toward=None,
        beam_tilt=0.0,
        marker_toward=Aim(landmark="pmi"),
        description="d",
        source="s",
        postures=POSTURES,
        expected_view="the heart",
    )
    ScanPlaneRule(landmarks=base.landmarks, **kw)  # well formed
    with pytest.raises(GuidanceError, match="weights"):
        ScanPlaneRule(landmarks=(("pmi", 0.5),), **kw)
    with pytest.raises(GuidanceError, match="beam_tilt"):
        ScanPlaneRule(landmarks=base.landmarks, **{**kw, "beam_tilt": 2.0})
    with pytest.raises(GuidanceError, match="postures"):
        ScanPlaneRule(landmarks=base.landmarks, **{**kw, "postures": ("kneeling",)})
    # A posture is offered or not offered with a reason; never silently either.
    with pytest.raises(TypeError):
        ScanPlaneRule(landmarks=base.landmarks, **{k: v for k, v in kw.items() if k != "postures"})
    with pytest.raises(GuidanceError, match="neither offered nor given a reason"):
        ScanPlaneRule(landmarks=base.landmarks, **{**kw, "postures": ("supine",)})
    rest = tuple((p, "against the bed") for p in POSTURES if p != "supine")
    ScanPlaneRule(landmarks=base.landmarks, **{**kw, "postures": ("supine",)}, not_offered=rest)
    with pytest.raises(GuidanceError, match="twice"):
        ScanPlaneRule(landmarks=base.landmarks, **kw, not_offered=(("prone", "against the bed"),))
    with pytest.raises(GuidanceError, match="reason"):
        blank = tuple((p, " ") for p, _ in rest)
        ScanPlaneRule(landmarks=base.landmarks, **{**kw, "postures": ("supine",)}, not_offered=blank)
    with pytest.raises(GuidanceError, match="exactly one"):
        Aim(landmark="pmi", direction=(1.0, 0.0, 0.0))
    with pytest.raises(GuidanceError, match="expected_view"):
        ScanPlaneRule(landmarks=base.landmarks, **{**kw, "expected_view": " "})


_CLOCK_IN_WORDS = re.compile(r"\((\d{1,2}):(\d\d)\)|\((\d{1,2}) o'clock\)")


@pytest.mark.parametrize("plane", PLANES)
def test_the_marker_reads_the_same_in_words_and_on_the_clock(plane):
    """What the approval dialog says of the marker (marker_description) names the clock position the
    rule's own description gives, where it gives one, and "cephalad" exactly for 12 o'clock."""
    clock = marker_clock(plane)
    words = marker_description(plane)
    assert words.endswith(f"({clock})") and len(words) > len(clock) + 3
    given = _CLOCK_IN_WORDS.search(RULES[plane].description)
    if given is not None:
        h, m = (given.group(1), given.group(2)) if given.group(1) else (given.group(3), "00")
        assert clock == f"{int(h)}:{m}", RULES[plane].description
    assert ("cephalad" in words) == (clock == "12:00")
    assert ("marker cephalad" in RULES[plane].description) == (clock == "12:00")


def test_clock_positions_wrap_at_twelve():
    assert clock_position(0.0) == clock_position(12.0) == "12:00"
    assert clock_position(10.5 + 3.0) == "1:30", "PLAX's 10:30 turned 90° clockwise"
    assert clock_position(-1.5) == "10:30"
    with pytest.raises(GuidanceError, match="unknown scan plane"):
        marker_clock("plx")


def test_docs_carry_the_current_rule_table():
    """docs/guidance.md shows the rules, the availability per posture and preset, and the reasons as they
    are (regenerate with `python -m pipeline.guidance table`)."""
    from pipeline.guidance.__main__ import availability_table, reasons_table, rule_table

    doc = (DOCS / "guidance.md").read_text()
    for table in (rule_table(), availability_table(), reasons_table()):
        for row in table.splitlines():
            assert row in doc, row
