"""The marker rig's geometry in the probe frame: what the detector and the printed cube must agree on."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.tracking import DEFAULT_RIG, MarkerRig, RigFace, TrackingError, cube_rig


def test_every_marker_is_a_square_of_its_size_on_its_face_facing_out():
    rig = DEFAULT_RIG
    assert len(rig.faces) == 6 and len(set(rig.ids)) == 6
    for f in rig.faces:
        c = rig.corners(f.marker_id)
        n = np.asarray(f.normal)
        sides = np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)
        np.testing.assert_allclose(sides, rig.marker_size, atol=1e-12)
        np.testing.assert_allclose((c - np.asarray(f.centre)) @ n, 0, atol=1e-12), "in the face's plane"
        # OpenCV's order seen from outside: top-left, top-right, bottom-right, bottom-left (clockwise on
        # screen, so that (right) x (down) points into the face, away from the viewer).
        right, down = c[1] - c[0], c[3] - c[0]
        assert np.cross(right, down) @ n < 0
        np.testing.assert_allclose((c[0] - c[3]) / rig.marker_size, f.up, atol=1e-12), "top edge toward up"


def test_the_default_cube_stands_on_a_corner_behind_the_probe():
    rig = DEFAULT_RIG
    centres = np.array([f.centre for f in rig.faces])
    centre = centres.mean(axis=0)
    np.testing.assert_allclose(centre[:2], 0, atol=1e-12), "on the probe's axis"
    for f in rig.faces:
        assert np.linalg.norm(np.asarray(f.centre) - centre) == pytest.approx(rig.face_size / 2)
    corners = np.vstack([rig.corners(i, rig.face_size) for i in rig.ids])
    assert corners[:, 2].max() == pytest.approx(-0.080), "its front corner touches the stem 80 mm behind the face"
    # The faces drawn are the cube's own: 8 distinct corners, each shared by three faces.
    distinct = np.unique(np.round(corners, 9), axis=0)
    assert len(distinct) == 8
    back = [f for f in rig.faces if f.normal[2] < 0]
    assert len(back) == 3, "three faces look back, toward a camera behind the probe"
    for f in back:
        assert np.degrees(np.arccos(-f.normal[2])) == pytest.approx(54.74, abs=0.01)


def test_a_malformed_rig_is_refused():
    face = RigFace(0, (0.0, 0.0, -0.1), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))
    with pytest.raises(TrackingError, match="fit its face"):
        MarkerRig("DICT_4X4_50", 0.05, 0.04, (face,))
    with pytest.raises(TrackingError, match="distinct ids"):
        MarkerRig("DICT_4X4_50", 0.03, 0.04, (face, face))
    with pytest.raises(TrackingError, match="orthogonal"):
        MarkerRig("DICT_4X4_50", 0.03, 0.04, (RigFace(1, (0, 0, 0), (0.0, 0.0, 1.0), (0.0, 0.6, 0.8)),))
    with pytest.raises(KeyError, match="not on this rig"):
        DEFAULT_RIG.corners(17)
    assert cube_rig(first_id=10).ids == tuple(range(10, 16))


def test_the_docs_carry_the_rigs_geometry():
    """docs/tracking.md's table is the default rig as the code has it (`python -m pipeline.tracking rig`)."""
    from pathlib import Path

    from pipeline.tracking.__main__ import rig_table

    doc = (Path(__file__).resolve().parents[3] / "docs" / "tracking.md").read_text()
    assert rig_table() in doc
