"""The parametric thoracic skeleton on Anny bodies: anatomical order, sides, posture, scale, JSON."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from pipeline.anatomy import (
    ICS_SPACES,
    LINES,
    REQUIRED_LANDMARKS,
    SIDES,
    AnatomyError,
    ParametricThorax,
    ThoracicSkeleton,
    fit_thoracic_skeleton,
    ics_name,
)
from pipeline.anatomy import proportions as P
from pipeline.body import PART_INDEX
from pipeline.errors import PipgError
from tests.pipeline.anatomy.bodies import posed, stature

POSTURES = ("supine", "left_lateral", "right_lateral")


@pytest.fixture(scope="module")
def fitted(anny):
    """posture -> (body, T_world_body, skeleton) for Anny's mean adult."""
    out = {}
    for posture in POSTURES:
        body, T = posed(anny, posture)
        out[posture] = (body, T, fit_thoracic_skeleton(body))
    return out


def level(sk: ThoracicSkeleton, p: np.ndarray) -> float:
    """Cranial coordinate of a W point along the thoracic long axis."""
    c, y = sk.long_axis()
    return float((np.asarray(p) - c) @ y)


def thorax_x(sk: ThoracicSkeleton, p: np.ndarray) -> float:
    return float(sk.to_thorax(p)[0])


def test_names_cover_the_contract(fitted):
    _, _, sk = fitted["supine"]
    names = set(sk.landmarks)
    assert set(REQUIRED_LANDMARKS) <= names
    for n in ("manubrium", "sternal_body", "left_sternoclavicular", "right_acromion", "t1", "t12"):
        assert n in names
    for side in SIDES:
        for line in LINES:
            for k in ICS_SPACES:
                assert ics_name(k, side, line) in names
    lines = set(sk.lines)
    expected = {"sternum", "sternum_outline", "spine", "midline", "thoracic_axis"}
    for side in SIDES:
        expected |= {f"rib_{side}_{k}" for k in range(1, 13)}
        expected |= {f"cartilage_{side}_{k}" for k in range(1, 11)}
        expected |= {f"costal_margin_{side}", f"clavicle_{side}"}
        expected |= {f"{side}_{line}" for line in LINES}
    assert expected <= lines
    for name, pts in sk.lines.items():
        assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) >= 2, name


@pytest.mark.parametrize("posture", POSTURES)
def test_landmarks_in_anatomical_order(fitted, posture):
    _, _, sk = fitted[posture]
    L = sk.landmarks
    chain = [
        "jugular_notch",
        "manubrium",
        "sternal_angle",
        "sternal_body",
        "xiphisternal_joint",
        "xiphoid",
        "subxiphoid",
    ]
    levels = [level(sk, L[n]) for n in chain]
    assert all(a > b for a, b in zip(levels, levels[1:], strict=False)), dict(zip(chain, levels, strict=True))
    # Intercostal spaces are numbered downward on every line, both sides.
    for side in SIDES:
        for line in LINES:
            lv = [level(sk, L[ics_name(k, side, line)]) for k in ICS_SPACES]
            assert all(a > b for a, b in zip(lv, lv[1:], strict=False)), (side, line, lv)
    # Vertebrae T1..T12 run caudally.
    lv = [level(sk, L[f"t{k}"]) for k in range(1, 13)]
    assert all(a > b for a, b in zip(lv, lv[1:], strict=False))
    # The 2nd intercostal space lies just below the sternal angle (where the 2nd cartilage joins).
    sa = level(sk, L["sternal_angle"])
    for side in SIDES:
        assert level(sk, L[ics_name(2, side, "sternal_border")]) < sa
        assert level(sk, L[ics_name(3, side, "sternal_border")]) < level(sk, L[ics_name(2, side, "sternal_border")])


@pytest.mark.parametrize("posture", POSTURES)
def test_patient_left_is_on_the_left(fitted, posture):
    _, T_wb, sk = fitted[posture]
    left_w = T_wb[:3, 0]  # the body's +x (patient left) in W
    L = sk.landmarks
    for line in LINES:
        for k in ICS_SPACES:
            lt, rt = L[ics_name(k, "left", line)], L[ics_name(k, "right", line)]
            assert (lt - rt) @ left_w > 0.02
            assert thorax_x(sk, lt) > 0 > thorax_x(sk, rt)
    assert thorax_x(sk, L["pmi"]) > 0.04
    assert (L["left_shoulder"] - L["right_shoulder"]) @ left_w > 0.2
    # Lines run medial to lateral in the order of LINES (anterior lines by distance from the midline).
    for side in SIDES:
        xs = [abs(thorax_x(sk, L[ics_name(4, side, line)])) for line in LINES[:5]]
        assert all(a < b for a, b in zip(xs, xs[1:], strict=False)), (side, xs)


@pytest.mark.parametrize("posture", POSTURES)
def test_thorax_frame_follows_the_body(fitted, posture):
    _, T_wb, sk = fitted[posture]
    T = sk.T_world_thorax
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(T[:3, 3], sk.landmarks["sternal_angle"])
    x_b, y_b, z_b = T_wb[:3, 0], T_wb[:3, 1], T_wb[:3, 2]
    assert R[:, 0] @ x_b > np.cos(np.deg2rad(5))  # left
    # The sternum leans back from the trunk axis by roughly 10–35° (manubrium posterior to the body).
    lean = np.rad2deg(np.arccos(R[:, 1] @ z_b))
    assert 5 < lean < 40
    assert R[:, 1] @ y_b > 0  # going up the sternum goes posterior
    assert R[:, 2] @ (-y_b) > np.cos(np.deg2rad(40))  # anterior


def test_skeleton_follows_the_posture(fitted):
    """Rigidly re-posing the body moves every landmark with it (same points in the body frame B)."""

    def in_body(posture):
        _, T_wb, sk = fitted[posture]
        return {k: (v - T_wb[:3, 3]) @ T_wb[:3, :3] for k, v in sk.landmarks.items()}

    ref = in_body("supine")
    for posture in ("left_lateral", "right_lateral"):
        other = in_body(posture)
        worst = max(np.linalg.norm(other[k] - ref[k]) for k in ref)
        assert worst < 0.003, (posture, worst)


def test_skeleton_lies_under_the_skin(fitted):
    body, _, sk = fitted["left_lateral"]
    mesh = body.trimesh()
    L = sk.landmarks
    sternal = ["jugular_notch", "sternal_angle", "xiphisternal_joint", "xiphoid"]
    pts = np.stack([L[n] for n in sternal])
    assert mesh.contains(pts).all()
    _, depth, _ = trimesh.proximity.closest_point(mesh, pts)
    presternal = sk.measurements["presternal_depth"]
    np.testing.assert_allclose(depth, presternal, atol=0.006)  # sternum ~1.5 cm under the anterior skin
    cage = np.vstack([sk.lines[n] for n in sk.lines if n.startswith(("rib_", "cartilage_", "costal_margin"))])
    cage = np.vstack([cage, *[L[n][None] for n in L if n.startswith(("ics", "lung_border"))]])
    assert mesh.contains(cage).all()
    _, d, _ = trimesh.proximity.closest_point(mesh, cage)
    assert d.min() > 0.5 * P.MIN_TISSUE  # clamped radially to MIN_TISSUE; oblique skin comes a little closer
    # Surface reference lines lie on the skin.
    skin = np.vstack([sk.lines[n] for n in sk.lines if n == "midline" or n.startswith(("left_", "right_"))])
    _, d, _ = trimesh.proximity.closest_point(mesh, skin)
    assert d.max() < 0.002


def test_vertebral_levels_of_the_sternal_landmarks(fitted):
    """Jugular notch at T2/T3, sternal angle at T4/T5, xiphisternal joint at T9 (Moore)."""
    _, _, sk = fitted["supine"]
    L = sk.landmarks
    t = {k: level(sk, L[f"t{k}"]) for k in range(1, 13)}
    assert t[2] > level(sk, L["jugular_notch"]) > t[3]
    assert t[4] > level(sk, L["sternal_angle"]) > t[5]
    assert abs(level(sk, L["xiphisternal_joint"]) - t[9]) < 0.25 * (t[8] - t[10])


def test_pmi_in_the_fifth_space_at_the_midclavicular_line(fitted):
    _, _, sk = fitted["supine"]
    L, m = sk.landmarks, sk.measurements
    pmi_x = thorax_x(sk, L["pmi"])
    assert 0.8 * m["midclavicular_left"] < pmi_x <= m["midclavicular_left"]
    lv = level(sk, L["pmi"])
    assert (
        level(sk, L[ics_name(5, "left", "midclavicular")]) - 0.01
        < lv
        < level(sk, L[ics_name(4, "left", "midclavicular")])
    )
    # Clavicle midpoint = midclavicular line; the clavicle runs from the notch to the shoulder.
    for side in SIDES:
        c = sk.lines[f"clavicle_{side}"]
        # (measured across the trunk axis, which the sternal frame's x deviates from slightly)
        assert abs(thorax_x(sk, 0.5 * (c[0] + c[-1]))) == pytest.approx(m[f"midclavicular_{side}"], abs=0.002)


def test_lower_lung_border_ribs(fitted):
    """The lower lung border: 6th rib at the midclavicular line, 8th rib at the midaxillary line."""
    _, _, sk = fitted["supine"]

    def dist_to(p, names):
        pts = np.vstack([sk.lines[n] for n in names])
        segs = np.linspace(0, 1, 20)[:, None, None]
        dense = np.vstack([(1 - segs) * pts[:-1] + segs * pts[1:]]).reshape(-1, 3)
        return np.linalg.norm(dense - p, axis=1).min()

    for side in SIDES:
        for line, rib in P.LUNG_BORDER_RIB.items():
            p = sk.landmarks[f"lung_border_{side}_{line}"]
            names = [f"rib_{side}_{rib}"] + ([f"cartilage_{side}_{rib}"] if rib <= 10 else [])
            assert dist_to(p, names) < 0.01, (side, line)


def _sternum_at_reference_stature(anny, gender: float, height: float) -> tuple[float, ThoracicSkeleton]:
    body, T = posed(anny, "supine", gender=gender, height=height)
    sk = fit_thoracic_skeleton(body)
    return sk.measurements["sternum_length"] * P.sex_blend(P.STATURE_REF, gender) / stature(body, T), sk


def test_sternum_length_scales_with_body_and_sex(anny):
    """Rescaled to the reference stature, the sternum matches the CT means within 10 %; taller is longer."""
    male_mean = sum(P.sex_blend(v, 0.0) for v in (P.MANUBRIUM_LENGTH, P.STERNAL_BODY_LENGTH, P.XIPHOID_LENGTH))
    female_mean = sum(P.sex_blend(v, 1.0) for v in (P.MANUBRIUM_LENGTH, P.STERNAL_BODY_LENGTH, P.XIPHOID_LENGTH))
    assert 0.15 <= male_mean <= 0.19 and 0.13 <= female_mean <= 0.16  # the CT series' ranges
    lengths = {}
    for gender, mean in ((0.0, male_mean), (1.0, female_mean)):
        for height in (0.2, 0.6):
            at_ref, sk = _sternum_at_reference_stature(anny, gender, height)
            assert at_ref == pytest.approx(mean, rel=0.10), (gender, height)
            lengths[gender, height] = sk.measurements
    for g in (0.0, 1.0):
        short, tall = lengths[g, 0.2], lengths[g, 0.6]
        assert tall["sternum_length"] > short["sternum_length"] * 1.1
        # Isometric scaling: sternum length / notch-to-hips is the same for a sex.
        assert tall["sternum_length"] / tall["notch_to_hips"] == pytest.approx(
            short["sternum_length"] / short["notch_to_hips"], rel=1e-9
        )
        assert tall["cage_half_width_left"] > short["cage_half_width_left"]
    assert lengths[0.0, 0.6]["sternum_length"] > lengths[1.0, 0.6]["sternum_length"]


def test_body_without_phenotype_gets_neutral_proportions(fitted):
    body, _, sk = fitted["supine"]
    anon = replace(body, model_name="scan", shape={})
    sk2 = fit_thoracic_skeleton(anon)
    assert sk2.measurements["gender"] == 0.5
    assert sk2.measurements["presternal_depth"] == pytest.approx(P.PRESTERNAL_DEPTH)
    # Anny's mean adult is gender 0.5, weight 0.5: the same skeleton.
    for k in sk.landmarks:
        np.testing.assert_allclose(sk2.landmarks[k], sk.landmarks[k], atol=1e-9)


def test_frame_refinement_has_converged(fitted):
    body, _, sk = fitted["supine"]
    sk3 = fit_thoracic_skeleton(body, backend=ParametricThorax(iterations=4))
    R, R3 = sk.T_world_thorax[:3, :3], sk3.T_world_thorax[:3, :3]
    angle = np.arccos(np.clip((np.trace(R.T @ R3) - 1) / 2, -1, 1))
    assert np.rad2deg(angle) < 1.0
    assert np.linalg.norm(sk.landmarks["pmi"] - sk3.landmarks["pmi"]) < 0.005


def test_json_round_trip(fitted):
    _, _, sk = fitted["left_lateral"]
    d = json.loads(json.dumps(sk.to_json()))
    assert d["format"] == "pipg-skeleton" and d["backend"] == "parametric"
    back = ThoracicSkeleton.from_json(d)
    assert set(back.landmarks) == set(sk.landmarks) and set(back.lines) == set(sk.lines)
    for k in sk.landmarks:
        np.testing.assert_array_equal(back.landmarks[k], sk.landmarks[k])
    for k in sk.lines:
        np.testing.assert_array_equal(back.lines[k], sk.lines[k])
    for k in sk.normals:
        np.testing.assert_array_equal(back.normals[k], sk.normals[k])
    np.testing.assert_array_equal(back.T_world_thorax, sk.T_world_thorax)
    assert dict(back.measurements) == dict(sk.measurements)


def test_skeleton_is_read_only(fitted):
    _, _, sk = fitted["supine"]
    with pytest.raises((TypeError, ValueError)):
        sk.landmarks["pmi"][0] = 0.0
    with pytest.raises(TypeError):
        sk.landmarks["pmi"] = np.zeros(3)  # type: ignore[index]


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.update(format="other"), "not a skeleton.json"),
        (lambda d: d.update(version=99), "version"),
        (lambda d: d["landmarks"].pop("pmi"), "lacks the landmarks"),
        (lambda d: d["landmarks"].update(pmi=[1.0, 2.0]), "3-vector"),
        (lambda d: d["lines"].update(spine=[[0.0, 0.0, 0.0]]), "polyline"),
        (lambda d: d.update(T_world_thorax=np.diag([2.0, 1, 1, 1]).tolist()), "rigid"),
        (lambda d: d.pop("lines"), "malformed"),
    ],
)
def test_malformed_skeleton_json_is_refused(fitted, mutate, message):
    d = json.loads(json.dumps(fitted["supine"][2].to_json()))
    mutate(d)
    with pytest.raises(AnatomyError, match=message) as e:
        ThoracicSkeleton.from_json(d)
    assert isinstance(e.value, PipgError)


def test_bodies_the_fit_cannot_use(fitted):
    body, _, _ = fitted["supine"]
    no_trunk = replace(body, part_labels=np.full_like(body.part_labels, PART_INDEX["left_thigh"]))
    with pytest.raises(AnatomyError, match="trunk"):
        fit_thoracic_skeleton(no_trunk)
    joints = body.joints.copy()
    joints[3] = np.nan  # neck
    with pytest.raises(AnatomyError, match="joints"):
        fit_thoracic_skeleton(replace(body, joints=joints))
    far = body.joints.copy()
    far[2] += np.array([5.0, 0.0, 0.0])  # thorax joint far outside the body
    with pytest.raises(AnatomyError):
        fit_thoracic_skeleton(replace(body, joints=far))
    assert isinstance(AnatomyError("x"), PipgError)
