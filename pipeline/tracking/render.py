"""Drawing the probe and its marker rig into a camera image (the simulated headset's frames, SIMULATION).

A pinhole camera with the frame's own intrinsics: every face of the transducer body, its stem and the
rig's cube is a quadrilateral projected with ``K``, drawn far to near (the boxes are convex and do not
interpenetrate, so painter's order is exact here); a face's brightness follows a directional light
(Lambert, with ambient), each marker's printed image is warped onto its face with OpenCV's
perspective warp. Then mild blur (the optics and motion) and sensor noise. Not a photoreal renderer:
what the detector is tested against is perspective, foreshortening, shading, blur and noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.geometry import transform_directions, transform_points
from pipeline.tracking.rig import DEFAULT_RIG, MarkerRig, TrackingError

#: The transducer body (half widths along x, y, and its length behind the face along -z) and the stem
#: joining it to the rig's cube (metres, in P): the shapes drawn, not the rig's measured geometry.
BODY = (0.007, 0.012, 0.060)
STEM = (0.005, 0.005, 0.020)
BODY_GREY = 70
#: Pixels per marker module in the textures warped onto the faces.
TEXTURE_PX = 160


@dataclass(frozen=True)
class Lighting:
    """A directional light: ``direction`` (3,) in C, the way the light travels; ``ambient`` in [0, 1]."""

    direction: tuple[float, float, float] = (0.3, 0.6, 1.0)
    ambient: float = 0.35


def _box_quads(half_x: float, half_y: float, z0: float, z1: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The six faces of an axis-aligned box in P as (corners (4,3), outward normal (3,))."""
    x, y = half_x, half_y
    v = np.array([[sx * x, sy * y, z] for z in (z0, z1) for sy in (-1, 1) for sx in (-1, 1)])
    # Vertex index: 4 * (z is z1) + 2 * (y > 0) + (x > 0).
    faces = [
        ([1, 3, 7, 5], (1, 0, 0)),
        ([0, 4, 6, 2], (-1, 0, 0)),
        ([2, 6, 7, 3], (0, 1, 0)),
        ([0, 1, 5, 4], (0, -1, 0)),
        ([4, 5, 7, 6], (0, 0, 1) if z1 > z0 else (0, 0, -1)),
        ([0, 2, 3, 1], (0, 0, -1) if z1 > z0 else (0, 0, 1)),
    ]
    return [(v[idx], np.asarray(n, float)) for idx, n in faces]


def marker_texture(rig: MarkerRig, marker_id: int, px: int = TEXTURE_PX) -> np.ndarray:
    """(px, px) uint8: a face as printed, the marker's black square and its white margin.

    Drawn large (a whole number of pixels per module and per margin) and reduced by area averaging, so
    that the marker's edges sit exactly where the rig says at any size.
    """
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, rig.dictionary))
    modules = dictionary.markerSize + 2  # the marker's bits and its one-module black border
    margin_share = (rig.face_size - rig.marker_size) / (2 * rig.face_size)
    inner = modules * 64
    margin = int(round(inner * margin_share / (1 - 2 * margin_share)))
    marker = cv2.aruco.generateImageMarker(dictionary, marker_id, inner)
    face = cv2.copyMakeBorder(marker, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
    return cv2.resize(face, (px, px), interpolation=cv2.INTER_AREA)


def _shade(normal_c: np.ndarray, light: Lighting) -> float:
    d = np.asarray(light.direction, float)
    d = d / np.linalg.norm(d)
    return light.ambient + (1.0 - light.ambient) * max(0.0, float(-normal_c @ d))


def render_probe(
    image: np.ndarray,
    K: np.ndarray,
    T_camera_probe: np.ndarray,
    rig: MarkerRig = DEFAULT_RIG,
    light: Lighting | None = None,
    blur_sigma_px: float = 0.6,
    noise_sd: float = 2.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """The probe and its rig drawn into a copy of ``image``.

    Args:
        image: (H,W,3) uint8 RGB background.
        K: (3,3) the camera's intrinsics for this image.
        T_camera_probe: (4,4) P to C.
        rig: The marker rig on the probe.
        light: The scene's light (default: from the upper left, behind the camera).
        blur_sigma_px: Gaussian blur of the whole frame (pixels; 0: none).
        noise_sd: Gaussian sensor noise (grey levels; 0: none).
        rng: Noise source (default: seeded 0, so that a frame renders the same every time).

    Raises:
        TrackingError: a malformed image or K.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise TrackingError(f"the background must be (H,W,3) uint8, got {image.shape} {image.dtype}")
    K = np.asarray(K, float)
    if K.shape != (3, 3):
        raise TrackingError(f"K must be 3x3, got {K.shape}")
    light = light or Lighting()
    out = image.copy()
    h, w = out.shape[:2]
    quads: list[tuple[float, np.ndarray, float, int | None]] = []  # (depth, corners in C, shade, marker id)
    body_z = -BODY[2]
    stem_z = body_z - STEM[2]
    parts = [
        _box_quads(BODY[0], BODY[1], body_z, 0.0),
        _box_quads(STEM[0], STEM[1], stem_z, body_z),
    ]
    for box in parts:
        for corners, n in box:
            quads.extend(_visible(corners, n, T_camera_probe, light, None))
    for f in rig.faces:
        face = rig.corners(f.marker_id, rig.face_size)
        quads.extend(_visible(face, np.asarray(f.normal), T_camera_probe, light, f.marker_id))
    for _, corners_c, shade, marker_id in sorted(quads, key=lambda q: -q[0]):
        uv = corners_c @ K.T
        uv = (uv[:, :2] / uv[:, 2:3]).astype(np.float32)
        if marker_id is None:
            grey = int(round(BODY_GREY * shade))
            cv2.fillConvexPoly(out, np.round(uv * 16).astype(np.int32), (grey, grey, grey), cv2.LINE_AA, shift=4)
            continue
        # A texture about twice the face's size on screen: bilinear sampling of a much finer one aliases
        # (there is no mip-mapping in a perspective warp). Its edges are at -0.5 and px - 0.5: OpenCV
        # puts pixel centres at integer coordinates, in the texture as in the image.
        side = float(np.max(np.linalg.norm(uv - np.roll(uv, 1, axis=0), axis=1)))
        tex = marker_texture(rig, marker_id, int(np.clip(2 * side, 32, 512)))
        n_px = float(tex.shape[0])
        src = np.array([[-0.5, -0.5], [n_px - 0.5, -0.5], [n_px - 0.5, n_px - 0.5], [-0.5, n_px - 0.5]], np.float32)
        H = cv2.getPerspectiveTransform(src, uv)
        warped = cv2.warpPerspective(tex, H, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
        mask = cv2.warpPerspective(np.full(tex.shape, 255, np.uint8), H, (w, h), flags=cv2.INTER_LINEAR)
        a = (mask.astype(np.float32) / 255.0)[..., None]
        lit = (warped.astype(np.float32) * shade)[..., None]
        out = (out.astype(np.float32) * (1 - a) + lit * a).astype(np.uint8)
    if blur_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur_sigma_px)
    if noise_sd > 0:
        rng = rng if rng is not None else np.random.default_rng(0)
        out = np.clip(out.astype(np.float32) + rng.normal(0.0, noise_sd, out.shape), 0, 255).astype(np.uint8)
    return out


def _visible(
    corners_p: np.ndarray, normal_p: np.ndarray, T_camera_probe: np.ndarray, light: Lighting, marker_id: int | None
) -> list[tuple[float, np.ndarray, float, int | None]]:
    """The face as seen, if it faces the camera and lies in front of it: [(depth, corners in C, shade, id)]."""
    c = transform_points(T_camera_probe, corners_p)
    n = transform_directions(T_camera_probe, normal_p[None])[0]
    if (c[:, 2] <= 0.02).any() or float(n @ c.mean(axis=0)) >= 0:
        return []
    return [(float(c[:, 2].mean()), c, _shade(n, light), marker_id)]
