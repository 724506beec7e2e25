"""The rig drawn into a frame lands where the camera model puts it (SIMULATION frames)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.geometry import make_transform, transform_points
from pipeline.tracking import DEFAULT_RIG, Lighting, TrackingError, marker_texture, render_probe
from pipeline.tracking.detect import detector_parameters

K = np.array([[520.0, 0, 319.5], [0, 520.0, 239.5], [0, 0, 1]])
GREY = np.full((480, 640, 3), 150, np.uint8)


def test_a_marker_texture_is_the_printed_face():
    tex = marker_texture(DEFAULT_RIG, 4, 100)
    assert tex.shape == (100, 100) and tex.dtype == np.uint8
    margin = round(100 * (DEFAULT_RIG.face_size - DEFAULT_RIG.marker_size) / (2 * DEFAULT_RIG.face_size))
    assert (tex[: margin - 1] == 255).all() and (tex[:, -(margin - 1) :] == 255).all(), "a white margin"
    assert tex[margin + 1, margin + 1] == 0, "then the marker's black border"
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    _, ids, _ = cv2.aruco.ArucoDetector(d).detectMarkers(tex)
    assert ids is not None and ids.ravel().tolist() == [4]


def test_the_drawn_corners_are_where_the_camera_projects_them():
    """Clean frames (no blur, no noise): the detector's corners lie within a pixel of the rig's corners
    projected by K, for every marker found, and within half a pixel on the median."""
    T = make_transform(Rotation.from_rotvec([0.15, -0.1, 0.4]).as_matrix(), [0.0, 0.0, 0.45])
    img = render_probe(GREY, K, T, blur_sigma_px=0, noise_sd=0)
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    detector = cv2.aruco.ArucoDetector(d, detector_parameters())
    corners, ids, _ = detector.detectMarkers(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
    assert ids is not None and len(ids) >= 2
    errors = []
    for i, c in zip(ids.ravel(), corners, strict=True):
        uv = transform_points(T, DEFAULT_RIG.corners(int(i))) @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        errors.append(np.linalg.norm(c.reshape(4, 2) - uv, axis=1))
    assert np.max(errors) < 1.0 and np.median(errors) < 0.5, errors


def test_drawing_leaves_the_background_alone_and_repeats_with_its_seed():
    T = make_transform(np.eye(3), [0.0, 0.0, 0.5])
    a = render_probe(GREY, K, T, rng=np.random.default_rng(1))
    b = render_probe(GREY, K, T, rng=np.random.default_rng(1))
    assert (GREY == 150).all() and np.array_equal(a, b)
    assert not np.array_equal(a, render_probe(GREY, K, T, rng=np.random.default_rng(2)))
    dark = render_probe(GREY, K, T, light=Lighting(ambient=0.1, direction=(0, 0, -1)), noise_sd=0)
    bright = render_probe(GREY, K, T, light=Lighting(ambient=0.1, direction=(0, 0, 1)), noise_sd=0)
    assert bright.astype(int).sum() > dark.astype(int).sum(), "a face lit from the camera's side is brighter"
    behind = make_transform(np.eye(3), [0.0, 0.0, -0.5])
    assert np.array_equal(render_probe(GREY, K, behind, blur_sigma_px=0, noise_sd=0), GREY), "behind the camera"
    with pytest.raises(TrackingError, match="uint8"):
        render_probe(GREY.astype(float), K, T)
