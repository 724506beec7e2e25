"""Probe poses on the skin of supine and lateral Anny bodies (rest pose), checked against each rule.

The other posture families (prone, semi-recumbent, seated, standing, limbs posed): test_posture_families.py.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from pipeline.anatomy import ThoracicSkeleton, fit_thoracic_skeleton
from pipeline.body import PART_INDEX
from pipeline.errors import PipgError
from pipeline.guidance import (
    PLANES,
    RULES,
    GuidanceError,
    marker_clock,
    place_probes,
    planes_for,
    rule_landmarks,
    rule_lines,
    targets_from_json,
    targets_to_json,
)
from pipeline.guidance.rules import Aim
from tests.pipeline.anatomy.bodies import posed
from tests.pipeline.guidance.anchors import DEG, angle, check_guideline_anchors, contact, signed_angle, tangential, unit

POSTURES = ("supine", "left_lateral", "right_lateral")  # the lying postures of tests.pipeline.anatomy.bodies


@pytest.fixture(scope="module")
def scenes(anny):
    """posture -> (body, T_world_body, skeleton, {plane: target}) with every plane ("all" preset)."""
    out = {}
    for posture in POSTURES:
        body, T = posed(anny, posture)
        sk = fit_thoracic_skeleton(body)
        out[posture] = (body, T, sk, {t.plane: t for t in place_probes(body, sk, posture, preset="all")})
    return out


def aim_direction(aim: Aim, sk: ThoracicSkeleton, at: np.ndarray) -> np.ndarray:
    if aim.landmark is not None:
        return unit(sk.landmarks[aim.landmark] - at)
    assert aim.direction is not None
    return unit(sk.T_world_thorax[:3, :3] @ np.asarray(aim.direction))


def test_the_skeleton_provides_what_the_rules_read(scenes):
    _, _, sk, _ = scenes["supine"]
    assert rule_landmarks() <= set(sk.landmarks)
    assert rule_lines() <= set(sk.lines)
    assert {"pmi", "jugular_notch", "subxiphoid", "right_acromion"} <= rule_landmarks()


@pytest.mark.parametrize("posture", POSTURES)
def test_one_target_per_offered_plane_in_rule_order(scenes, posture):
    body, _, sk, _ = scenes[posture]
    targets = place_probes(body, sk, posture)
    assert tuple(t.plane for t in targets) == planes_for(posture, "paper")
    if posture == "left_lateral":
        assert {"a4c", "lung_l_cpa"}.isdisjoint(t.plane for t in targets)
    assert tuple(t.plane for t in place_probes(body, sk, posture, preset="all")) == PLANES


@pytest.mark.parametrize("posture", POSTURES)
def test_probe_frames_are_rigid_and_point_into_the_patient(scenes, posture):
    body, _, _, targets = scenes[posture]
    mesh = body.trimesh()
    for t in targets.values():
        R = t.T_world_probe[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(R[:, 0], np.cross(R[:, 1], R[:, 2]), atol=1e-9)  # x = y × z
        assert t.beam @ t.surface_normal < -0.05, t.plane  # beam enters the skin
        assert t.on_surface, t.plane
        deeper = t.position + 0.02 * t.beam * max(0.3, -(t.beam @ t.surface_normal))
        assert mesh.contains(deeper[None])[0], t.plane


@pytest.mark.parametrize("posture", POSTURES)
@pytest.mark.parametrize("offset", [0.003, 0.01])
def test_targets_sit_on_the_skin_pushed_in_by_the_offset(scenes, posture, offset):
    body, _, sk, _ = scenes[posture]
    mesh = body.trimesh()
    targets = place_probes(body, sk, posture, preset="all", contact_offset=offset)
    pos = np.stack([t.position for t in targets])
    skin = np.stack([contact(t, offset) for t in targets])
    _, d_skin, _ = trimesh.proximity.closest_point(mesh, skin)
    assert d_skin.max() < 0.001  # the contact point is on the skin
    d = trimesh.proximity.signed_distance(mesh, pos)  # positive inside
    depth = np.array([offset * -(t.beam @ t.surface_normal) for t in targets])
    np.testing.assert_allclose(d, depth, atol=0.003)
    assert (d > 0).all()


@pytest.mark.parametrize("posture", POSTURES)
def test_beam_and_marker_follow_each_rule(scenes, posture):
    _, _, sk, targets = scenes[posture]
    for plane, t in targets.items():
        rule = RULES[plane]
        p = contact(t)
        n_in = (
            -t.surface_normal
            if rule.tilt_reference == "skin"
            else -unit(sum(w * sk.normal_of(n) for n, w in rule.landmarks))
        )
        if rule.rotate_from is not None:
            base = targets[rule.rotate_from]
            np.testing.assert_allclose(t.position, base.position, atol=1e-12)
            np.testing.assert_allclose(t.beam, base.beam, atol=1e-12)
            assert signed_angle(base.marker, t.marker, t.beam) == pytest.approx(rule.rotation, abs=1e-6)
            continue
        # Beam.
        if rule.beam_toward is None:
            assert angle(t.beam, n_in) < 0.5 * DEG, plane
        elif rule.beam_toward.line is not None:  # exactly toward a line: the beam's ray meets it
            line = sk.lines[rule.beam_toward.line]
            dense = np.vstack([np.linspace(a, b, 50) for a, b in zip(line[:-1], line[1:], strict=True)])
            v = dense - p
            miss = np.linalg.norm(v - np.outer(v @ t.beam, t.beam), axis=1)
            assert miss.min() < 0.005, plane
        else:
            a = aim_direction(rule.beam_toward, sk, p)
            if rule.beam_tilt is None:
                assert angle(t.beam, a) < 0.5 * DEG, plane
            else:
                assert angle(t.beam, n_in) == pytest.approx(rule.beam_tilt, abs=0.5 * DEG), plane
                assert angle(tangential(t.beam, n_in), tangential(a, n_in)) < 0.5 * DEG, plane
        # Marker: the aim projected onto the probe face.
        m = aim_direction(rule.marker_toward, sk, p)
        assert angle(t.marker, tangential(m, t.beam)) < 0.5 * DEG, plane


@pytest.mark.parametrize("posture", POSTURES)
def test_the_placed_marker_points_where_the_console_says(scenes, posture):
    """The clock position an expert reads before approving (marker_clock) is where the placed probe's
    marker points on the chest: its +y in the thorax frame (x left, y cranial, z anterior), seen from in front."""
    _, _, sk, targets = scenes[posture]
    for plane, t in targets.items():
        m = sk.T_world_thorax[:3, :3].T @ t.marker
        placed_hours = (np.degrees(np.arctan2(m[0], m[1])) / 30.0) % 12
        h, mm = (int(x) for x in marker_clock(plane).split(":"))
        off = abs((placed_hours - (h % 12 + mm / 60.0) + 6.0) % 12 - 6.0)
        # A probe that faces the chest from in front reads within half an hour; one on the side of the chest
        # or laid nearly flat (SC4C) is seen obliquely from in front, so its reading may drift further.
        frontal = -(sk.T_world_thorax[:3, :3].T @ t.beam)[2] > np.cos(np.deg2rad(40.0))
        assert off <= (0.5 if frontal else 1.5), (
            f"{posture} {plane}: placed at {placed_hours:.2f} h, said {marker_clock(plane)}"
        )


@pytest.mark.parametrize("posture", POSTURES)
def test_guideline_anchors(scenes, posture):
    _, _, sk, T = scenes[posture]
    check_guideline_anchors(sk, T)


def test_targets_follow_the_posture(scenes):
    """A rigidly re-posed body gets the same targets in its body frame."""

    def in_body(posture):
        _, T_wb, _, targets = scenes[posture]
        Rb = T_wb[:3, :3]
        return {p: (Rb.T @ (t.position - T_wb[:3, 3]), Rb.T @ t.T_world_probe[:3, :3]) for p, t in targets.items()}

    ref = in_body("supine")
    for posture in ("left_lateral", "right_lateral"):
        for p, (pos, R) in in_body(posture).items():
            assert np.linalg.norm(pos - ref[p][0]) < 0.003, (posture, p)
            assert angle(R[:, 2], ref[p][1][:, 2]) < 3 * DEG and angle(R[:, 1], ref[p][1][:, 1]) < 3 * DEG, (posture, p)


def test_missed_ray_falls_back_to_the_nearest_surface_point(scenes):
    body, _, sk, targets = scenes["supine"]
    hole_at = contact(targets["plax"])
    centres = body.vertices[body.faces].mean(axis=1)
    keep = np.linalg.norm(centres - hole_at, axis=1) > 0.04
    holed = replace(body, faces=body.faces[keep])
    out = {t.plane: t for t in place_probes(holed, sk, "supine", preset="all")}
    assert not out["plax"].on_surface and not out["psax"].on_surface
    assert all(t.on_surface for p, t in out.items() if p not in ("plax", "psax"))
    # It lies on what is left of the skin, near the hole's rim.
    mesh = holed.trimesh()
    _, d, _ = trimesh.proximity.closest_point(mesh, contact(out["plax"])[None])
    assert d[0] < 0.001
    assert 0.02 < np.linalg.norm(contact(out["plax"]) - hole_at) < 0.08


def test_chest_skin_labelled_as_an_arm_still_receives_the_probe(scenes):
    """Where an arm lies on the chest, the wall's skin may carry the arm's label: the probe still lands on it."""
    body, _, sk, targets = scenes["supine"]
    at = contact(targets["lung_l_lat"])
    labels = body.part_labels.copy()
    labels[np.linalg.norm(body.vertices - at, axis=1) < 0.05] = PART_INDEX["left_upper_arm"]
    relabelled = replace(body, part_labels=labels)
    t = {x.plane: x for x in place_probes(relabelled, sk, "supine", preset="all")}["lung_l_lat"]
    assert t.on_surface
    assert np.linalg.norm(t.position - targets["lung_l_lat"].position) < 0.002


def test_targets_json_round_trip(scenes):
    body, _, sk, _ = scenes["left_lateral"]
    targets = place_probes(body, sk, "left_lateral")
    d = json.loads(json.dumps(targets_to_json(targets)))
    assert list(d) == ["targets"]
    for entry in d["targets"]:
        assert set(entry) == {"plane", "T_world_probe", "wxyz", "position", "landmark", "rule", "on_surface"}
        R = np.asarray(entry["T_world_probe"])[:3, :3]
        w, x, y, z = entry["wxyz"]
        assert w >= 0
        from scipy.spatial.transform import Rotation

        np.testing.assert_allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), R, atol=1e-9)
        np.testing.assert_allclose(entry["position"], np.asarray(entry["T_world_probe"])[:3, 3])
    back = targets_from_json(d)
    assert [t.plane for t in back] == [t.plane for t in targets]
    for a, b in zip(back, targets, strict=True):
        np.testing.assert_array_equal(a.T_world_probe, b.T_world_probe)
        assert (a.landmark, a.rule, a.on_surface) == (b.landmark, b.rule, b.on_surface)
        assert a.to_json() == b.to_json()


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"targets": "x"}, "targets"),
        ({"targets": [{"plane": "plax"}]}, "lacks"),
        (
            {
                "targets": [
                    {
                        "plane": "plax",
                        "T_world_probe": np.diag([2.0, 1, 1, 1]).tolist(),
                        "wxyz": [1, 0, 0, 0],
                        "position": [0, 0, 0],
                        "landmark": "a",
                        "rule": "r",
                        "on_surface": True,
                    }
                ]
            },
            "rigid",
        ),
    ],
)
def test_malformed_targets_json(bad, match):
    with pytest.raises(GuidanceError, match=match):
        targets_from_json(bad)


def test_bad_requests(scenes):
    body, _, sk, _ = scenes["supine"]
    with pytest.raises(GuidanceError, match="posture"):
        place_probes(body, sk, "kneeling")
    with pytest.raises(GuidanceError, match="preset"):
        place_probes(body, sk, "supine", preset="nope")
    with pytest.raises(GuidanceError, match="contact_offset"):
        place_probes(body, sk, "supine", contact_offset=0.5)
    d = sk.to_json()
    del d["landmarks"]["ics3_left_parasternal"]
    d["normals"].pop("ics3_left_parasternal", None)
    with pytest.raises(GuidanceError, match="ics3_left_parasternal") as e:
        place_probes(body, ThoracicSkeleton.from_json(d), "supine")
    assert isinstance(e.value, PipgError)


@pytest.mark.parametrize(
    "shape",
    [dict(gender=1.0, weight=1.0), dict(gender=0.0, weight=0.0, height=0.2), dict(gender=0.0, muscle=1.0, height=0.8)],
    ids=["heavy-female", "lean-short-male", "muscular-tall-male"],
)
def test_other_phenotypes_get_valid_targets(anny, shape):
    body, _ = posed(anny, "left_lateral", **shape)
    sk = fit_thoracic_skeleton(body)
    targets = place_probes(body, sk, "left_lateral", preset="all")
    assert all(t.on_surface for t in targets)
    skin = np.stack([contact(t) for t in targets])
    _, d, _ = trimesh.proximity.closest_point(body.trimesh(), skin)
    assert d.max() < 0.001
    assert all(t.beam @ t.surface_normal < -0.05 for t in targets)
