"""The ``pointcloud`` prior provider: a body prior from the point cloud alone, no RGB model.

For captures without mesh-recovery priors (a cloud-only import, a depth-only headset). The
posture, facing and placement come from the hypothesis search of
:mod:`pipeline.registration.posture_search`; its winner is the single prior the rest of the
registration starts from, and the search itself (support, patient points, the runner-up's
margin) stays on the provider for the quality gate.
"""

from __future__ import annotations

import numpy as np

from pipeline.body import BodyModel, PosedBody
from pipeline.capture import Capture
from pipeline.registration.posture_search import SearchConfig, SearchResult, search_posture
from pipeline.registration.priors import ViewPrior

SOURCE = "pointcloud"


class PointCloudPriors:
    """Prior provider that needs no RGB model (see the module docstring).

    Attributes:
        search: The last capture's search outcome (None before :meth:`priors` ran).
    """

    name = "pointcloud"

    def __init__(self, body: BodyModel, config: SearchConfig = SearchConfig()):
        self.body = body
        self.config = config
        self.search: SearchResult | None = None

    def priors(self, capture: Capture) -> list[ViewPrior]:
        points = np.asarray(capture.pointcloud.points, np.float64)
        origins = capture.ray_origins()
        rng = np.random.default_rng(self.config.seed)
        colors = capture.pointcloud.colors
        self.search = search_posture(self.body, points, origins, rng, capture.posture_hint, self.config, colors)
        params = self.search.best.params
        posed: PosedBody = self.body.posed(params)
        return [
            ViewPrior(
                None, posed.vertices, posed.faces, posed.part_labels, posed.joints, None, None, SOURCE, params=params
            )
        ]


__all__ = ["PointCloudPriors", "SOURCE"]
