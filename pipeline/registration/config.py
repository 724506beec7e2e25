"""Configuration of a registration run; every number the pipeline uses is here, with its unit."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

# The paper's ablation (Table 2), pipeline.spec.MODES: "rgb_only" fits the fused priors alone;
# "icp_only" fits them after the depth-constrained ICP (the point cloud corrects their depth, nothing
# more: no body-part-segmented points P_bparts); "full" also fits the segmented point cloud.
from pipeline.spec import Mode


@dataclass(frozen=True)
class ICPConfig:
    """Depth-constrained ICP along each camera's optical axis (paper, Methods)."""

    delta_min: float = -0.25  # m; δ is clipped to [delta_min, delta_max]
    delta_max: float = 0.25
    delta_prior: float = 0.0  # δ0 (m): the depth prior
    prior_weight: float = 0.005  # λ = prior_weight · Σ w_i (the pull relative to the data term)
    huber: float = 0.01  # m; Huber threshold of the IRLS weights
    max_correspondence: float = 0.15  # m; farther nearest neighbours are dropped
    max_iterations: int = 30
    tolerance: float = 1e-4  # m; stop when δ changes less
    max_vertices: int = 2500  # visible prior vertices used per view (random subset)
    normal_neighbours: int = 12  # k for the point-cloud normals (PCA)
    parts: tuple[str, ...] = ("upper_torso", "lower_torso")  # prior vertices used (empty: all)
    max_view_deviation: float = 0.25  # m; a view whose joints lie farther from the other views' is left out


@dataclass(frozen=True)
class SegmentationConfig:
    """Label transfer from the registered prior vertices to the point cloud."""

    neighbours: int = 8  # k nearest prior vertices voting per point
    max_distance: float = 0.04  # m; points farther from every prior vertex stay unlabelled
    claim_radius: float = 0.02  # m; a fused-prior vertex with no labelled point this close is an orphan
    crop_margin: float = 0.12  # m; points farther than this from every prior vertex are never considered


@dataclass(frozen=True)
class FitConfig:
    """Body-model fitting: weights of the loss terms and the staged schedule."""

    w_bparts: float = 1.0
    w_orphans: float = 0.05  # the orphan discount
    w_pose: float = 0.02  # ‖θ − θ0‖²
    w_pose_prior: float = 0.002  # the body model's pose prior hook
    w_shape: float = 0.001  # weak: the bounds wall stops extreme shapes; more pulls every patient toward the mean
    w_support: float = 10.0  # the body rests on the bed: neither sinks into it nor floats above it
    # m: a lying patient presses into an exam mattress: the body's lowest point lies between
    # support_depth[0] below and support_depth[1] above the visible mattress top (0.5–2.5 cm in).
    support_depth: tuple[float, float] = (0.025, -0.005)
    torso_weight: float = 3.0  # the torso counts this much more than other parts
    huber: float = 0.015  # m
    max_points: int = 6000  # labelled points used (random subset)
    max_orphans: int = 1500
    iterations: tuple[int, int, int] = (20, 25, 30)  # global, torso, all
    learning_rates: tuple[float, float, float] = (0.02, 0.01, 0.008)
    correspondence_every: int = 5  # recompute nearest vertices every N iterations
    resegment: bool = True  # label the points again from the fit after the torso stage (full mode)


@dataclass(frozen=True)
class PriorFitConfig:
    """Fit of the body model to the fused prior meshes: gives θ0, β0 and the initialisation."""

    max_vertices_per_view: int = 800
    iterations: tuple[int, int] = (15, 30)
    learning_rates: tuple[float, float] = (0.03, 0.012)
    huber: float = 0.02
    w_joints: float = 2.0
    w_shape: float = 0.01
    w_pose_prior: float = 0.01


@dataclass(frozen=True)
class BeddingConfig:
    """What counts as bedding under the head, a pillow (:mod:`pipeline.registration.bedding`); m and m²."""

    heights: tuple[float, float] = (0.03, 0.25)  # its top lies this high above the support
    max_tilt_deg: float = 5.0  # its top plane is level with the support
    level_cos: float = 0.95  # and so are its points' normals (within ~18°)
    tolerance: float = 0.012  # points within this of its top plane are on it
    cell: float = 0.05  # grid cell of its footprint
    # Its top covers at least min_area and spans min_extent both ways: simulated pillows cover
    # 0.11–0.22 m², 0.45 m across or more; real bodies' level patches (abdomen, thighs) ≤ 0.105 m².
    min_area: float = 0.10
    min_extent: float = 0.30
    explained: float = 0.03  # a point this close to the placed body is explained by it
    min_unexplained: float = 0.6  # the share of its points the placed body must leave unexplained


@dataclass(frozen=True)
class SearchConfig:
    """Numbers of the prior-free start (:mod:`pipeline.registration.posture_search`)."""

    headings: int = 8  # rolls tried about each cranial axis (a full circle)
    refine: int = 4  # distinct hypotheses refined by a short fit (see posture_search._diverse)
    candidate_margin: float = 0.05  # m of cost by which a second person-sized object must beat the first to be fitted
    rigid_iterations: int = 12  # trimmed rigid ICP per hypothesis, before it is scored
    # No posture family lowers the head more than this below the horizontal (W's +z is up), so
    # no start is tried with it lower: an upright person's long axis is otherwise tried head-down.
    max_head_down_deg: float = 30.0
    cluster_link: float = 0.04  # m, points closer than this belong to one object
    min_cluster_points: int = 400
    max_points: int = 20_000  # points used by the search (random subset)
    free_space_weight: float = 0.25  # m per unit share of free-space violations, in the ranking cost
    face_weight: float = 0.08  # m per unit share of the faces seen near a start's head that look the other way
    find_faces: bool = True  # look for faces in the patient's colours (pipeline.registration.face_cue)
    support_min_fraction: float = 0.03  # of the points, for a horizontal plane to count as support
    seed: int = 0
    place_legs: bool = True  # search the winner's leg layout (pipeline.registration.limb_placement)
    place_arms: bool = True  # and then its arm layout
    facing_check: bool = True  # refine the winner turned around (front and back swapped) too; keep the better
    # Take a pillow the lying winner leaves unexplained out of the patient's points, and refine again.
    remove_bedding: bool = True
    bedding: BeddingConfig = BeddingConfig()
    # The short fit of each refined hypothesis: the visible model onto the scan, a subset of the
    # scan onto the model, a lying start kept on its support plane.
    refine_iterations: tuple[int, int] = (10, 20)  # global, everything
    refine_learning_rates: tuple[float, float] = (0.02, 0.01)
    refine_huber: float = 0.02  # m
    refine_normal_neighbours: int = 12  # k for the patient's normals (PCA)
    refine_max_points: int = 3000  # scan points pulled onto the model (random subset)
    refine_scan_distance: float = 0.12  # m; longer vertex → scan correspondences are dropped
    refine_w_scan: float = 1.0  # the visible model onto the scan
    refine_w_points: float = 0.5  # the scan subset onto the model
    refine_w_pose_prior: float = 0.01
    refine_w_shape: float = 0.02
    refine_w_support: float = 10.0
    refine_support_sink: float = 0.025  # m; the body's lowest allowed surface lies this far below the plane
    refine_support_gap: float = 0.03  # m; its lowest point may float at most this far above that surface


@dataclass(frozen=True)
class RegistrationConfig:
    """What a registration does.

    Attributes:
        mode: ``full``, ``icp_only`` or ``rgb_only`` (the paper's Table 2 configurations).
        priors: ``auto`` (the capture's priors if it has any, else ``pointcloud``), ``capture``,
            ``pointcloud``, or another provider registered in :mod:`pipeline.registration.providers`.
        body_model: ``anny`` or ``smplx``.
        smplx_dir: Folder of the SMPL-X model files (``smplx`` only); None reads ``$PIPG_SMPLX_DIR``.
        guidance_preset: Which scan planes are offered per posture (see pipeline.guidance).
    """

    mode: Mode = "full"
    priors: str = "auto"
    body_model: str = "anny"
    smplx_dir: str | None = None
    guidance_preset: str = "paper"
    icp: ICPConfig = ICPConfig()
    segmentation: SegmentationConfig = SegmentationConfig()
    prior_fit: PriorFitConfig = PriorFitConfig()
    fit: FitConfig = FitConfig()
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def body_model_options(self) -> dict[str, Any]:
        """Keyword options for :func:`pipeline.body.load_body_model` of :attr:`body_model`."""
        if self.body_model == "smplx" and self.smplx_dir is not None:
            return {"model_dir": self.smplx_dir}
        return {}
