"""The ``pointcloud`` prior provider: a body prior from the point cloud alone, no RGB model.

For captures without mesh-recovery priors. It finds the bed plane (RANSAC),
isolates the patient (the largest connected cluster on the bed), takes the
body's long axis from the cluster (PCA), then finds the posture, the head end
and the position by comparing the patient's top-down height map with that of
the body model lying in each posture, sized to the cluster's length; a short
unlabelled fit snaps the winner onto the points. A posture hint in the
capture, when present, restricts the search to that posture.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pipeline.body import BodyModel, BodyParams, PosedBody
from pipeline.body.ik import limb_pose
from pipeline.capture import POSTURES, Capture
from pipeline.geometry import normalize
from pipeline.registration.fitting import EVERYTHING, GLOBAL, ScanTerm, Stage, fit
from pipeline.registration.icp import estimate_normals
from pipeline.registration.priors import RegistrationError, ViewPrior
from pipeline.registration.scene_analysis import Plane, find_bed_plane

SOURCE = "pointcloud"
_CELL = 0.04  # m, resolution of the height maps
_TRUNCATE = 0.08  # m, largest height mismatch a cell can contribute

# Generic lying postures (segment directions in B). Deliberately plain: the fit adapts the limbs.
_LYING_LIMBS: dict[str, dict[str, tuple[float, float, float]]] = {
    "supine": {
        "left_shoulder": (0.25, 0.0, -0.97),
        "right_shoulder": (-0.25, 0.0, -0.97),
        "left_elbow": (0.15, -0.1, -0.98),
        "right_elbow": (-0.15, -0.1, -0.98),
        "left_hip": (0.06, 0.0, -1.0),
        "right_hip": (-0.06, 0.0, -1.0),
        "left_knee": (0.04, 0.0, -1.0),
        "right_knee": (-0.04, 0.0, -1.0),
    },
    "left_lateral": {
        "left_shoulder": (0.1, -0.7, 0.7),
        "right_shoulder": (-0.1, -0.4, -0.9),
        "left_elbow": (-0.3, -0.5, 0.8),
        "right_elbow": (0.0, -0.8, -0.6),
        "left_hip": (0.05, -0.35, -0.94),
        "right_hip": (-0.05, -0.6, -0.8),
        "left_knee": (0.05, 0.1, -0.99),
        "right_knee": (-0.05, 0.2, -0.98),
    },
}
_LYING_LIMBS["right_lateral"] = {
    k.replace("left", "@").replace("right", "left").replace("@", "right"): (-x, y, z)
    for k, (x, y, z) in _LYING_LIMBS["left_lateral"].items()
}
assert set(_LYING_LIMBS) == set(POSTURES)


@dataclass(frozen=True, eq=False)
class PatientLayout:
    """Where and how the patient lies, as read off the point cloud.

    Attributes:
        bed: The support plane.
        points: (M,3) the patient's points.
        head_direction: (3,) unit vector along the bed toward the head.
        posture: Estimated (or hinted) posture.
        length: Extent of the patient along the body axis (m).
        params: The body model placed there (before the snap fit).
        scores: Best height-map mismatch (m, truncated mean) of each candidate "posture/head end"; lower is better.
    """

    bed: Plane
    points: np.ndarray
    head_direction: np.ndarray
    posture: str
    length: float
    params: BodyParams
    scores: dict[str, float]


@dataclass(frozen=True)
class _BedFrame:
    """Bed-aligned coordinates: along the body axis, across the bed, height above the bed."""

    bed: Plane
    origin: np.ndarray
    axis: np.ndarray
    side: np.ndarray

    def coords(self, points: np.ndarray) -> np.ndarray:
        c = points - self.origin
        return np.column_stack([c @ self.axis, c @ self.side, self.bed.height(points)])


def isolate_patient(points: np.ndarray, bed: Plane, link: float = 0.03) -> np.ndarray:
    """Indices of the largest connected cluster of points standing on the bed."""
    h = bed.height(points)
    above = np.flatnonzero((h > 0.015) & (h < 0.8))
    if len(above) < 200:
        raise RegistrationError("nothing lies on the bed: no patient found in the point cloud")
    if len(above) > 60_000:
        above = np.sort(np.random.default_rng(0).choice(above, 60_000, replace=False))
    tree = cKDTree(points[above])
    _, comp = connected_components(tree.sparse_distance_matrix(tree, link, output_type="coo_matrix"), directed=False)
    return above[comp == np.bincount(comp).argmax()]


def _height_map(coords: np.ndarray, shape: tuple[int, int], offset: tuple[float, float]) -> np.ndarray:
    """Max height per cell of a top-down grid whose first cell starts at ``offset`` (along, across)."""
    H = np.zeros(shape)
    i = np.floor((coords[:, 0] - offset[0]) / _CELL).astype(int)
    j = np.floor((coords[:, 1] - offset[1]) / _CELL).astype(int)
    ok = (i >= 0) & (i < shape[0]) & (j >= 0) & (j < shape[1])
    np.maximum.at(H, (i[ok], j[ok]), np.maximum(coords[ok, 2], 0.0))
    return H


def _orientation(posture: str, cranial: np.ndarray, up: np.ndarray) -> np.ndarray:
    """R_world_body for a posture: columns are B's left, posterior and cranial axes in W."""
    R = np.zeros((3, 3))
    R[:, 2] = cranial
    if posture == "supine":  # the posterior axis points down
        R[:, 1] = -up
        R[:, 0] = np.cross(R[:, 1], R[:, 2])
    else:  # the lateral axis of the side lain on points down
        R[:, 0] = -up if posture == "left_lateral" else up
        R[:, 1] = np.cross(R[:, 2], R[:, 0])
    return R


def _height_shape(body: BodyModel, stature: float) -> torch.Tensor:
    """(1,S) mean shape with the height coefficient (when the model has one) set for ``stature``."""
    shape = body.mean_shape.clone()
    if "height" in body.shape_names:
        k = body.shape_names.index("height")
        grid = np.linspace(0.0, 1.0, 9)
        p = body.default_params(batch_size=len(grid))
        p.shape[:, k] = torch.as_tensor(grid, dtype=p.shape.dtype)
        with torch.no_grad():
            z = body(p).vertices[..., 2]
        shape[k] = float(np.interp(stature, (z.amax(1) - z.amin(1)).double().numpy(), grid))
    return shape[None]


def _lying_params(body: BodyModel, posture: str, stature: float, R: np.ndarray) -> BodyParams:
    params = body.default_params()
    params.shape = _height_shape(body, stature).to(params.shape.dtype)
    rest = body.posed(params)
    params.pose = torch.as_tensor(limb_pose(rest.joints, _LYING_LIMBS[posture]), dtype=params.pose.dtype)[None]
    return params.with_transform(torch.as_tensor(R, dtype=params.global_orient.dtype)[None], torch.zeros(1, 3, dtype=params.translation.dtype))


def analyse_layout(body: BodyModel, points: np.ndarray, rng: np.random.Generator, posture_hint: str | None) -> PatientLayout:
    """Bed, patient, posture and head end, and the body placed there.

    The patient's top-down height map is compared with that of the body model lying in each
    posture with its head at either end, over shifts along and across the bed; the closest
    wins. Why a template rather than rules: a pillow, folded arms or flexed knees fool simple
    profile rules (widest or highest section), not a whole-body comparison.
    """
    bed = find_bed_plane(points, rng)
    patient = points[isolate_patient(points, bed)]
    up = bed.normal
    centre = patient.mean(axis=0)
    flat = (patient - centre) - np.outer((patient - centre) @ up, up)
    _, _, vt = np.linalg.svd(flat, full_matrices=False)
    axis = normalize(vt[0] - (vt[0] @ up) * up)
    frame = _BedFrame(bed, centre, axis, normalize(np.cross(up, axis)))
    obs = frame.coords(patient)
    lo, hi = np.percentile(obs[:, 0], [0.5, 99.5])
    length = float(hi - lo)
    pad = 0.4
    shape = (int(np.ceil((length + 2 * pad) / _CELL)), int(np.ceil(1.2 / _CELL)))
    offset = (lo - pad, -0.6)
    H_obs = _height_map(obs, shape, offset)

    best: tuple | None = None
    scores: dict[str, float] = {}
    candidates = [
        (posture, head, roll)
        for posture in ([posture_hint] if posture_hint else list(POSTURES))
        for head in (axis, -axis)
        # Patients on their side are rarely at exactly 90°: try a roll forward and back too.
        for roll in ((0.0,) if posture == "supine" else (-0.35, 0.0, 0.35))
    ]
    for posture, head, roll in candidates:
        stature = length + (0.03 if posture == "supine" else 0.12)  # lying on the side flexes hips and knees
        R = Rotation.from_rotvec(roll * head).as_matrix() @ _orientation(posture, head, up)
        params = _lying_params(body, posture, stature, R)
        tpl = frame.coords(body.posed(params).vertices)
        lift = tpl[:, 2].min()
        tpl[:, 2] -= lift
        # Centre the template on the patient, then search whole-cell shifts.
        base = np.array([(lo + hi - tpl[:, 0].min() - tpl[:, 0].max()) / 2, np.median(obs[:, 1]) - np.median(tpl[:, 1])])
        tpl[:, :2] += base
        H_tpl = _height_map(tpl, shape, offset)
        key = f"{posture}/{'+' if head is axis else '-'}axis"
        for di in range(-6, 7):
            for dj in range(-3, 4):
                # Truncated: a misplaced limb costs as much as a missing one, no more, so that
                # a blurry average body (supine) does not beat the right posture with bent knees.
                diff = np.abs(np.roll(H_tpl, (di, dj), axis=(0, 1)) - H_obs)
                cost = float(np.mean(np.minimum(diff, _TRUNCATE)))
                scores[key] = min(scores.get(key, np.inf), cost)
                if best is None or cost < best[0]:
                    best = (cost, posture, head, params, base + _CELL * np.array([di, dj]), lift)
    assert best is not None
    _, posture, head, params, (along, across), lift = best
    # The template's shift, and its lowest point 1 cm into the mattress.
    t = frame.axis * along + frame.side * across - up * (lift + 0.01)
    params.translation = params.translation + torch.as_tensor(t, dtype=params.translation.dtype)[None]
    return PatientLayout(bed, patient, head, posture, length, params, scores)


def snap_to_points(body: BodyModel, layout: PatientLayout) -> BodyParams:
    """A short fit of the placed body onto the patient's points, without part labels.

    The model's upward-facing vertices are pulled onto the scan (not the scan onto the model),
    so that bedding in the cluster — the pillow around the head — attracts nothing.
    """
    tree = cKDTree(layout.points)
    term = ScanTerm("scan", layout.points, estimate_normals(layout.points, tree, 12), layout.bed.normal, 0.12, 1.0)
    stages = [Stage("global", 25, 0.02, GLOBAL), Stage("all", 30, 0.01, EVERYTHING)]
    fitted, _ = fit(
        body, layout.params, [term], stages, huber_k=0.02, w_pose_prior=0.01, w_shape=0.02,
        support=(layout.bed.normal, layout.bed.offset - 0.025, 0.02), w_support=10.0,
    )  # fmt: skip
    return fitted


class PointCloudPriors:
    """Prior provider that needs no RGB model (see the module docstring)."""

    name = "pointcloud"

    def __init__(self, body: BodyModel):
        self.body = body

    def layout(self, capture: Capture) -> PatientLayout:
        return analyse_layout(self.body, np.asarray(capture.pointcloud.points, np.float64), np.random.default_rng(0), capture.posture_hint)

    def priors(self, capture: Capture) -> list[ViewPrior]:
        layout = self.layout(capture)
        params = snap_to_points(self.body, layout)
        posed: PosedBody = self.body.posed(params)
        return [ViewPrior(None, posed.vertices, posed.faces, posed.part_labels, posed.joints, None, None, SOURCE, params=params)]
