"""The registration: capture in, registered body (and, downstream, guidance) out.

Stages, each timed: priors → depth ICP → fusion (joints, one shared shape in
the prior fit) → segmentation → body fit. The ablation modes of the paper's Table 2 switch stages off:
``rgb_only`` fits the raw priors and stops; ``icp_only`` fits the priors after
the depth ICP and stops (the point cloud enters only through the ICP, no
body-part-segmented points P_bparts); ``full`` goes on to fit the segmented
point cloud.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from pipeline.body import JOINT_NAMES, BodyModel, BodyParams, PosedBody, load_body_model
from pipeline.capture import Capture
from pipeline.postures import classify_posture
from pipeline.progress import ProgressCallback, StagedProgress
from pipeline.registration.config import RegistrationConfig
from pipeline.registration.errors import RegistrationError
from pipeline.registration.fitting import (
    EVERYTHING,
    GLOBAL,
    TORSO,
    BedSupport,
    FitLog,
    FitSettings,
    PosePrior,
    PosePull,
    ShapePenalty,
    Stage,
    SurfaceTerm,
    TermSpec,
    fit,
)
from pipeline.registration.fusion import fuse_joints
from pipeline.registration.icp import CloudIndex, ICPResult, register_priors
from pipeline.registration.pointcloud_prior import PointCloudPriors
from pipeline.registration.prior_fit import PriorFit, fit_priors
from pipeline.registration.priors import ViewPrior
from pipeline.registration.providers import get_provider
from pipeline.registration.quality import Quality, assess_quality
from pipeline.registration.scene_analysis import Plane, Support, analyse_support, support_mask
from pipeline.registration.segmentation import UNLABELLED, Segmentation, find_orphans, near_priors, segment_points
from pipeline.spec import MODES

MIN_POINTS = 500  # fewer points near the patient cannot constrain a body


@dataclass(frozen=True, eq=False)
class BodyRegistration:
    """What the registration stages produce (before anatomy and guidance).

    Attributes:
        params: Fitted body parameters.
        body: The fitted body in W.
        body_model: The body model's name.
        posture: Estimated posture.
        point_labels: (N,) part per capture point, -1 unlabelled.
        orphans: Vertex ids of the fused prior that no point claimed.
        icp: ICP outcome per view id.
        prior_fit: The fused prior.
        fit_log: Loss breakdown of the final fit.
        residuals: Statistics of the distance from labelled points to the nearest fitted vertex (m).
        timings: Seconds per stage.
        warnings: Things a user should know (e.g. posture hint disagrees).
        segmentation: The segmentation stage's output: the prior vote, before the fit relabels the points.
        rejected_views: Views whose prior the ICP could not place, left out of fusion and fitting.
        quality: The quality gate's verdict (None in rgb_only mode, which sees no point cloud).
        support: What the patient rests on, as the scene shows it.
    """

    params: BodyParams
    body: PosedBody
    body_model: str
    posture: str
    point_labels: np.ndarray
    orphans: np.ndarray
    icp: dict[str, ICPResult]
    prior_fit: PriorFit
    fit_log: FitLog
    residuals: dict[str, float]
    timings: dict[str, float]
    warnings: list[str] = field(default_factory=list)
    segmentation: Segmentation | None = None
    rejected_views: tuple[str, ...] = ()
    quality: Quality | None = None
    support: Support | None = None


class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - t


def estimate_posture(body: PosedBody, up: np.ndarray | None = None) -> str:
    """The posture (one of :data:`pipeline.postures.POSTURES`) a fitted body shows, relative to ``up`` (default +z)."""
    return classify_posture(dict(zip(JOINT_NAMES, body.joints)), np.array([0.0, 0.0, 1.0]) if up is None else up)


def _resting_plane(support: Support, priors: list[ViewPrior]) -> Plane | None:
    """The plane the priors rest on (their lowest points within 20 cm of it), or None (seated, held, unseen).

    A lying body rests on the bed, a standing one on the floor; a seated one's chair seat rarely
    shows as a plane, so it gets none.
    """
    joints = np.nanmedian(np.stack([p.joints for p in priors]), axis=0)
    lowest = np.concatenate([p.vertices for p in priors])
    try:
        posture = classify_posture(dict(zip(JOINT_NAMES, joints)), support.up)
    except (KeyError, ValueError, FloatingPointError):
        posture = "supine"
    if posture == "seated" or not np.all(np.isfinite(joints)):
        return None
    planes = (support.plane, support.floor) if posture != "standing" else (support.floor, support.plane)
    for plane in planes:
        if plane is not None and abs(float(np.percentile(plane.height(lowest), 0.5))) < 0.20:
            return plane
    return None


def _check_cloud(capture: Capture, priors: list[ViewPrior], margin: float, patient: np.ndarray) -> np.ndarray:
    """(N,) bool: the points off the bed and near the priors, or a RegistrationError if too few."""
    pts = np.asarray(capture.pointcloud.points, np.float64)
    if len(pts) < MIN_POINTS:
        raise RegistrationError(f"the point cloud has {len(pts)} points; at least {MIN_POINTS} are needed")
    near = near_priors(pts, priors, margin) & patient
    if near.sum() < MIN_POINTS:
        n_off_bed = int(patient.sum())
        if n_off_bed < max(50, 0.01 * len(pts)):  # a few stray points: clutter, not a patient
            raise RegistrationError(
                f"only {n_off_bed} of {len(pts)} points lie above the bed plane: "
                "the point cloud shows no patient on the bed"
            )
        if near.sum() >= 0.2 * n_off_bed:  # most of what is off the bed is on the patient: there is just too little
            why = "the point cloud is too sparse on the patient (accumulate more depth frames)"
        else:
            why = "the point cloud and the priors do not overlap (check the camera poses and units)"
        raise RegistrationError(
            f"only {int(near.sum())} of {len(pts)} points lie off the bed within {margin:.2f} m of the body priors, "
            f"at least {MIN_POINTS} are needed: {why}"
        )
    return near


def register_body(
    capture: Capture,
    config: RegistrationConfig = RegistrationConfig(),
    progress: ProgressCallback | None = None,
    body: BodyModel | None = None,
) -> BodyRegistration:
    """Run the registration stages on a capture.

    Raises:
        RegistrationError: when the input cannot be registered (the message says why).
    """
    if config.mode not in MODES:
        raise RegistrationError(f"unknown mode {config.mode!r}; choose one of {', '.join(MODES)}")
    # In running order: StagedProgress lays the stages end to end.
    steps = StagedProgress(progress, {"priors": 1, "icp": 1, "prior_fit": 3, "segmentation": 0.5, "fitting": 4})
    timer = _Timer()
    rng = np.random.default_rng(config.seed)
    body = body or load_body_model(config.body_model, **config.body_model_options())
    warnings: list[str] = []

    steps("priors")
    with timer("priors"):
        provider = get_provider(config.priors, capture, body)
        if config.mode == "rgb_only" and provider.name == "pointcloud":
            raise RegistrationError(
                "mode rgb_only fits the RGB mesh-recovery priors alone, but this capture's priors would come from the "
                "point cloud (provider 'pointcloud'); send a capture with priors, or use mode full or icp_only"
            )
        priors = provider.priors(capture)

    pts = np.asarray(capture.pointcloud.points, np.float64)
    labels = np.full(len(pts), UNLABELLED, dtype=np.int64)
    icp: dict[str, ICPResult] = {}
    patient = np.ones(len(pts), dtype=bool)
    bed = None
    rejected: tuple[str, ...] = ()
    search = provider.search if isinstance(provider, PointCloudPriors) else None
    support = search.support if search is not None else None
    if config.mode != "rgb_only":
        steps("icp")
        with timer("support"):
            if support is None:
                support = analyse_support(pts, rng)
            bed = _resting_plane(support, priors)
            for plane in (support.plane, support.floor):
                if plane is not None:
                    # The resting plane and what lies below it are support; other planes only where they are.
                    patient &= ~support_mask(pts, plane) if plane is bed else np.abs(plane.height(pts)) >= 0.012
            if search is not None and search.bedding is not None:
                patient &= ~search.bedding.contains(pts)
            if support.kind == "none":
                warnings.append(
                    "no support plane (bed or floor) found: the patient is not separated from what they rest on"
                )
        with timer("icp"):
            near = _check_cloud(capture, priors, config.icp.max_correspondence + 0.1, patient)
            if capture.views and any(p.view is not None for p in priors):
                cloud = CloudIndex.build(pts[near], config.icp.normal_neighbours)
                priors, icp = register_priors(priors, cloud, config.icp, rng)
                priors, rejected = _drop_unplaced_views(priors, icp, config, warnings)

    with timer("fusion"):  # after the ICP, so that the joints carry the corrected depths
        joints = fuse_joints(priors, {v.id: v.timestamp for v in capture.views})
    steps("prior_fit")
    with timer("prior_fit"):
        fused = fit_priors(body, priors, joints, config.prior_fit, rng, progress=lambda f: steps("prior_fit", f))

    orphans = np.zeros(0, dtype=np.int64)
    params, log = fused.params, fused.log
    seg = None
    if config.mode != "rgb_only":
        steps("segmentation")
        with timer("segmentation"):
            seg = segment_points(pts, priors, config.segmentation, patient)
            labels = seg.labels
    if config.mode == "full":
        n_patient = int(np.sum(labels >= 0))
        if n_patient < MIN_POINTS:
            raise RegistrationError(
                f"only {n_patient} points could be attributed to the patient; at least {MIN_POINTS} are needed"
            )
        steps("fitting")
        with timer("fitting"):
            # A point-cloud prior is a template placed on the same points: its unseen surface is the
            # template's guess, not knowledge an RGB model brings, so its orphans pull toward nothing.
            # Without the pull the simulated prior-free torso median went 13.4 → 10.3 mm (SIMULATION).
            orphan_weight = 0.0 if search is not None else config.fit.w_orphans
            params, log, labels, orphans = _fit_cloud(
                body, fused, pts, labels, patient, bed, config, orphan_weight, rng, lambda f: steps("fitting", f)
            )

    posed = body.posed(params)
    up = support.up if support is not None else np.array([0.0, 0.0, 1.0])
    posture = estimate_posture(posed, up)
    quality = None
    if config.mode != "rgb_only" and support is not None:
        with timer("quality"):
            quality = assess_quality(posed, pts, capture.ray_origins(), labels, patient, support, posture, search)
    if capture.posture_hint and capture.posture_hint != posture:
        warnings.append(f"the fitted posture is {posture} but the capture's hint says {capture.posture_hint}")
    steps("fitting", 1.0)
    return BodyRegistration(
        params=params,
        body=posed,
        body_model=body.name,
        posture=posture,
        point_labels=labels,
        orphans=orphans,
        icp=icp,
        prior_fit=fused,
        fit_log=log,
        residuals=_residuals(posed, pts, labels),
        timings=timer.seconds,
        warnings=warnings,
        segmentation=seg,
        rejected_views=rejected,
        quality=quality,
        support=support,
    )


def _drop_unplaced_views(
    priors: list[ViewPrior], icp: dict[str, ICPResult], config: RegistrationConfig, warnings: list[str]
) -> tuple[list[ViewPrior], tuple[str, ...]]:
    """The priors the ICP could place, and the views left out (each with a warning).

    A view is left out when its ICP failed, or when its joints lie far from where the other
    views put them (the views' consistency, which the fusion relies on): the ICP only slides a
    prior along its optical axis, so a prior misplaced across it stays misplaced.
    """
    joints = np.stack([p.joints for p in priors])  # (P,J,3)
    deviation = np.linalg.norm(joints - np.median(joints, axis=0), axis=2).mean(axis=1) if len(priors) >= 3 else None
    keep: list[ViewPrior] = []
    reasons: dict[str, str] = {}
    for i, p in enumerate(priors):
        result = icp.get(p.view) if p.view is not None else None
        why = None if result is None else result.failure(config.icp)
        if why is None and deviation is not None and deviation[i] > config.icp.max_view_deviation:
            why = f"its body lies {deviation[i]:.2f} m from where the other views put it"
        if why is None:
            keep.append(p)
        else:
            reasons[str(p.view)] = why
    if not keep:
        raise RegistrationError(
            "the depth ICP could place none of the priors on the point cloud "
            "(check that the camera poses and the point cloud share one world frame, in metres): "
            + "; ".join(f"view {view}: {why}" for view, why in reasons.items())
        )
    warnings.extend(f"view {view} left out: {why}" for view, why in reasons.items())
    return keep, tuple(reasons)


def _fit_cloud(
    body: BodyModel,
    fused: PriorFit,
    pts: np.ndarray,
    labels: np.ndarray,
    eligible: np.ndarray,
    bed: Plane | None,
    config: RegistrationConfig,
    orphan_weight: float,
    rng: np.random.Generator,
    progress,
) -> tuple[BodyParams, FitLog, np.ndarray, np.ndarray]:
    """Fit the body to the segmented point cloud (L_bparts) and the orphans (L_orphans, weighted
    ``orphan_weight``; 0 leaves the term out, the orphans are still found and returned).

    Returns the parameters, the log, the final labels and orphans. With ``fit.resegment`` the points are
    labelled again from the body fitted after the torso stage — it lies closer to the cloud than any
    prior — before the last stage.
    """
    fc = config.fit
    stages = [
        Stage("global", fc.iterations[0], fc.learning_rates[0], GLOBAL),
        Stage("torso", fc.iterations[1], fc.learning_rates[1], TORSO),
        Stage("all", fc.iterations[2], fc.learning_rates[2], EVERYTHING),
    ]
    rounds = [stages[:2], stages[2:]] if fc.resegment else [stages]
    settings = FitSettings(huber_k=fc.huber, torso_weight=fc.torso_weight, correspondence_every=fc.correspondence_every)
    total = sum(s.iterations for s in stages)
    params, log, done = fused.params, FitLog(), 0
    reference = fused.body  # the orphans' targets: the fused prior
    for i, schedule in enumerate(rounds):
        if i > 0:
            current = body.posed(params)
            prior = ViewPrior(
                None, current.vertices, current.faces, current.part_labels, current.joints, None, None, "fit"
            )
            labels = segment_points(pts, [prior], config.segmentation, eligible).labels
        keep_all = np.flatnonzero(labels >= 0)
        orphans = find_orphans(
            reference.vertices, reference.part_labels, pts[keep_all], labels[keep_all], config.segmentation.claim_radius
        )
        keep = keep_all if len(keep_all) <= fc.max_points else rng.choice(keep_all, fc.max_points, replace=False)
        terms: list[TermSpec] = [SurfaceTerm("bparts", pts[keep], labels[keep], fc.w_bparts)]
        if len(orphans) and orphan_weight > 0:
            take = orphans if len(orphans) <= fc.max_orphans else rng.choice(orphans, fc.max_orphans, replace=False)
            terms.append(SurfaceTerm("orphans", reference.vertices[take], reference.part_labels[take], orphan_weight))
        terms += [PosePull(fused.params.pose, fc.w_pose), PosePrior(fc.w_pose_prior), ShapePenalty(fc.w_shape)]
        if bed is not None:
            terms.append(BedSupport(bed.normal, bed.offset - fc.support_depth[0], sum(fc.support_depth), fc.w_support))
        n = sum(s.iterations for s in schedule)

        def round_progress(f: float, done: int = done, n: int = n) -> None:
            progress((done + f * n) / total)

        params, round_log = fit(body, params, terms, schedule, settings, round_progress)
        done += n
        log.stages.update(round_log.stages)
        log.terms = round_log.terms
    return params, log, labels, orphans


def _residuals(posed: PosedBody, pts: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    """Distance from the labelled points to the nearest fitted vertex (m)."""
    lab = labels >= 0
    if not lab.any():
        return {}
    d, _ = cKDTree(posed.vertices).query(pts[lab])
    return {
        "points": int(lab.sum()),
        "mean": float(d.mean()),
        "median": float(np.median(d)),
        "p95": float(np.percentile(d, 95)),
    }


__all__ = ["BodyRegistration", "estimate_posture", "register_body"]
