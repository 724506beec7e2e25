"""The benchmark's metrics on hand-made geometry: a box-shaped "patient" whose top face is the chest.

The box spans z ∈ [-0.2, 0.2] (top face, the skin under the probe, at z = 0.2), x, y ∈ [-0.5, 0.5];
its outward normal on top is +z, so a probe held over it looks down −z.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from pipeline.anatomy import REQUIRED_LANDMARKS, ThoracicSkeleton
from pipeline.anatomy.surface import BodySurface
from pipeline.benchmark import NoviceConfig, score_plane, simulate_novice, skin_contact, torso_errors
from pipeline.benchmark.metrics import depth_error, predicted_skin_point
from pipeline.body import JOINT_NAMES, PART_INDEX, PosedBody
from pipeline.guidance import ProbeTarget

TOP = 0.2
PRESS = 0.003
STILL = NoviceConfig(position_sd=0.0, tilt_sd=0.0, spin_sd=0.0, press_depth=PRESS)


def box_body(part: str = "upper_torso", center=(0.0, 0.0, 0.0), extents=(1.0, 1.0, 0.4)) -> PosedBody:
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(center)
    v, f = np.asarray(box.vertices, float), np.asarray(box.faces, np.int64)
    return PosedBody(v, f, np.full(len(v), PART_INDEX[part]), np.zeros((len(JOINT_NAMES), 3)))


def merged(*bodies: PosedBody) -> PosedBody:
    vs, fs, ls, n = [], [], [], 0
    for b in bodies:
        vs.append(b.vertices)
        fs.append(b.faces + n)
        ls.append(b.part_labels)
        n += len(b.vertices)
    return PosedBody(np.vstack(vs), np.vstack(fs), np.concatenate(ls), np.zeros((len(JOINT_NAMES), 3)))


@pytest.fixture(scope="module")
def skin() -> BodySurface:
    return BodySurface(box_body())


DOWN = np.diag([1.0, -1.0, -1.0])  # probe rotation: beam (+z of P) along −z of W, marker along −y


def probe(position, R=DOWN, plane="plax", normal=(0.0, 0.0, 1.0), on_surface=True) -> ProbeTarget:
    """A target at ``position`` with rotation ``R`` and predicted outward skin normal ``normal``."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, position
    return ProbeTarget(plane, T, "test", "test", on_surface, np.asarray(normal, float))


def tilted(deg: float) -> np.ndarray:
    """The default probe rotation tilted by ``deg`` about the world x axis (beam leaves −z)."""
    return Rotation.from_euler("x", deg, degrees=True).as_matrix() @ DOWN


def score(skin, predicted, truth, novice=STILL, seed=0):
    return score_plane(skin, predicted, truth, np.array([0.0, 0.0, 1.0]), novice, np.random.default_rng(seed))


def test_a_probe_7mm_above_the_skin_along_its_beam_has_e_depth_7mm(skin):
    # The predicted skin lies 7 mm above the true one; the predicted probe is pressed 3 mm into it.
    pred = probe([0.05, -0.02, TOP + 0.007 - PRESS])
    truth = probe([0.05, -0.02, TOP - PRESS])
    s = score(skin, pred, truth)
    assert s.e_depth == pytest.approx(0.007, abs=1e-9)
    assert s.depth_signed == pytest.approx(0.007, abs=1e-9)  # the predicted surface floats above
    assert s.contact == "forward"
    assert s.e_depth_beam == pytest.approx(0.007, abs=1e-9) and s.e_depth_normal == pytest.approx(0.007, abs=1e-9)
    # A still novice ends exactly on the truth: e_utility = e_anatomy = 7 mm along the normal, here 0.
    assert s.e_anatomy == pytest.approx(0.007, abs=1e-9)
    assert s.e_utility == pytest.approx(0.0, abs=1e-9)


def test_a_probe_inside_the_body_is_found_behind_its_beam(skin):
    pred = probe([0.1, 0.1, TOP - 0.005 - PRESS])
    s = score(skin, pred, probe([0.1, 0.1, TOP - PRESS]))
    assert s.contact == "backward"
    assert s.e_depth == pytest.approx(0.005, abs=1e-9)
    assert s.depth_signed == pytest.approx(-0.005, abs=1e-9)


def test_a_perfect_registration_scores_zero(skin):
    t = probe([0.0, 0.0, TOP - PRESS])
    s = score(skin, t, t)
    assert s.e_depth == pytest.approx(0.0, abs=1e-12)
    assert s.e_anatomy == 0.0 and s.e_utility == pytest.approx(0.0, abs=1e-12)
    assert s.target_tilt == pytest.approx(0.0, abs=1e-7) and s.target_spin == pytest.approx(0.0, abs=1e-7)


def test_a_tilted_beam_multiplies_the_depth_error_only_when_pushed_along_the_beam(skin):
    # 7 mm too high, beam tilted 60° from the skin normal: along the beam the skin is 7/cos60° = 14 mm away.
    R = tilted(60.0)
    skin_pred = np.array([0.0, 0.0, TOP + 0.007])
    pred = probe(skin_pred + PRESS * R[:, 2], R)
    truth = probe([0.0, 0.0, TOP - PRESS])
    by_normal = score(skin, pred, truth, NoviceConfig(0.0, 0.0, 0.0, PRESS, push="normal"))
    by_beam = score(skin, pred, truth, NoviceConfig(0.0, 0.0, 0.0, PRESS, push="beam"))
    assert by_normal.e_depth == pytest.approx(0.007, abs=1e-9)
    assert by_beam.e_depth == pytest.approx(0.014, abs=1e-9)
    # Both variants are always recorded, whichever one the table uses.
    assert by_normal.e_depth_beam == pytest.approx(by_beam.e_depth) and by_beam.e_depth_normal == pytest.approx(
        by_normal.e_depth
    )


def test_a_beam_line_that_misses_the_skin_falls_back_to_the_nearest_skin_point(skin):
    # Beside the box, beam horizontal (+x of W), pointing away from it: no crossing either way.
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # columns x, y, z(beam) = +x
    c = skin_contact(skin, np.array([0.6, 0.0, 0.3]), R[:, 2])
    assert c.method == "nearest"
    np.testing.assert_allclose(c.point, [0.5, 0.0, 0.2], atol=1e-9)  # the box's nearest edge


def test_the_push_ignores_an_arm_lying_on_the_chest():
    # An "arm" box 3 cm above the chest: the novice moves it aside, so the contact is the chest.
    body = merged(box_body(), box_body("left_upper_arm", center=(0.0, 0.0, TOP + 0.05), extents=(0.3, 0.1, 0.04)))
    surf = BodySurface(body)
    c = skin_contact(surf, np.array([0.0, 0.0, TOP + 0.1]), np.array([0.0, 0.0, -1.0]))
    assert c.method == "forward"
    np.testing.assert_allclose(c.point, [0.0, 0.0, TOP], atol=1e-9)


def test_depth_error_is_the_distance_between_the_predicted_and_true_skin_points(skin):
    t = probe([0.0, 0.0, 0.25])
    p = predicted_skin_point(t, PRESS)
    np.testing.assert_allclose(p, [0.0, 0.0, 0.25 + PRESS])
    e, signed = depth_error(p, skin_contact(skin, p, t.beam), t.beam)
    assert e == pytest.approx(0.05 + PRESS) and signed == pytest.approx(0.05 + PRESS)


def test_orientation_errors_of_known_rotations(skin):
    truth = probe([0.0, 0.0, TOP - PRESS])
    s = score(skin, probe([0.0, 0.0, TOP - PRESS], tilted(12.0)), truth)
    assert np.rad2deg(s.target_tilt) == pytest.approx(12.0, abs=1e-6)
    spun = Rotation.from_euler("z", 7.0, degrees=True).as_matrix() @ DOWN
    s = score(skin, probe([0.0, 0.0, TOP - PRESS], spun), truth)
    assert np.rad2deg(s.target_spin) == pytest.approx(7.0, abs=1e-6)
    assert s.target_tilt == pytest.approx(0.0, abs=1e-7)


def test_the_novice_slips_along_the_skin_by_the_configured_spread(skin):
    sd = 0.01
    novice = NoviceConfig(position_sd=sd, tilt_sd=0.0, spin_sd=0.0, press_depth=PRESS)
    t = probe([0.0, 0.0, TOP - PRESS])
    slips = []
    for seed in range(400):
        g = simulate_novice(skin, t, novice, np.random.default_rng(seed))
        # The guided probe stays on the skin, pressed in, and slips tangentially only.
        assert g.position[2] == pytest.approx(TOP - PRESS, abs=1e-9)
        slips.append(np.linalg.norm(g.position[:2]))
    # A 2-D isotropic normal slip has a Rayleigh-distributed length with mean sd·sqrt(pi/2).
    assert np.mean(slips) == pytest.approx(sd * np.sqrt(np.pi / 2), rel=0.1)
    # Seeded: the same stream gives the same novice.
    a = simulate_novice(skin, t, novice, np.random.default_rng(5)).T_world_probe
    b = simulate_novice(skin, t, novice, np.random.default_rng(5)).T_world_probe
    np.testing.assert_array_equal(a, b)


def test_the_novice_tilts_by_the_configured_spread(skin):
    novice = NoviceConfig(position_sd=0.0, tilt_sd=np.deg2rad(5.0), spin_sd=0.0, press_depth=PRESS)
    t = probe([0.0, 0.0, TOP - PRESS])
    tilts = [score(skin, t, t, novice, seed).guided_tilt for seed in range(300)]
    # |N(0, σ²)| has mean σ·sqrt(2/pi).
    assert np.rad2deg(np.mean(tilts)) == pytest.approx(5.0 * np.sqrt(2 / np.pi), rel=0.12)


def skeleton(R: np.ndarray) -> ThoracicSkeleton:
    T = np.eye(4)
    T[:3, :3] = R
    return ThoracicSkeleton({n: np.zeros(3) for n in REQUIRED_LANDMARKS}, {}, T)


def test_torso_tilt_and_spin_of_known_rotations():
    base = Rotation.from_euler("zyx", [20, -10, 5], degrees=True).as_matrix()
    truth = skeleton(base)
    # Tilting the chest normal by 9° about the thorax's left axis: tilt 9°, no spin.
    tilt, spin = torso_errors(skeleton(base @ Rotation.from_euler("x", 9, degrees=True).as_matrix()), truth)
    assert np.rad2deg(tilt) == pytest.approx(9.0, abs=1e-6) and np.rad2deg(spin) == pytest.approx(0.0, abs=1e-5)
    # Turning about the chest normal by 6°: spin 6°, no tilt.
    tilt, spin = torso_errors(skeleton(base @ Rotation.from_euler("z", 6, degrees=True).as_matrix()), truth)
    assert np.rad2deg(tilt) == pytest.approx(0.0, abs=1e-5) and np.rad2deg(spin) == pytest.approx(6.0, abs=1e-6)
