"""Stage 1, priors: human-mesh priors for each view.

A :class:`PriorProvider` turns a capture into per-view body meshes with part
labels and joint estimates, each in its camera frame C. This module is the
interface the stages read; the providers are registered by name in
:mod:`pipeline.registration.providers` (which imports them, so that this module
imports none of the stages built on it). Providers:

* ``capture`` — the priors shipped in the capture (an external SAM 3D Body
  service, or the simulator);
* ``pointcloud`` — no RGB model: the body model is placed where the point cloud
  shows the patient lying (see :mod:`pipeline.registration.pointcloud_prior`);
* ``sam3d_body`` — the place for running SAM 3D Body on the views; it needs
  the model's weights and a GPU service, so it is registered by the deployment
  that has them (:func:`~pipeline.registration.providers.register_provider`),
  not shipped here.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from pipeline.body import JOINT_NAMES, PART_INDEX, BodyParams
from pipeline.capture import Capture
from pipeline.geometry import transform_points
from pipeline.registration.errors import RegistrationError


@dataclass(frozen=True, eq=False)
class ViewPrior:
    """One prior mesh, already mapped to the world frame.

    Attributes:
        view: The view id, or None for a prior not tied to a camera (no depth ICP then).
        vertices: (V,3) float64 vertices in W.
        faces: (F,3) int64 triangles.
        part_labels: (V,) int part index into PART_NAMES.
        joints: (J,3) float64 canonical joints in W (JOINT_NAMES order; NaN where the prior has none).
        optical_axis: (3,) unit optical axis of the view's camera in W (None without a view).
        camera_center: (3,) camera centre in W (None without a view).
        source: Who produced it.
        params: Parameters of the fitting body model that produced this mesh, when known
            (the ``pointcloud`` provider's); the prior fit then starts, and may stop, there.
    """

    view: str | None
    vertices: np.ndarray
    faces: np.ndarray
    part_labels: np.ndarray
    joints: np.ndarray
    optical_axis: np.ndarray | None
    camera_center: np.ndarray | None
    source: str
    params: BodyParams | None = None

    def shifted(self, delta: float) -> ViewPrior:
        """This prior moved by ``delta`` metres along its optical axis."""
        if self.optical_axis is None:
            raise ValueError("a prior without a camera has no optical axis")
        off = delta * self.optical_axis
        return replace(self, vertices=self.vertices + off, joints=self.joints + off, params=None)


class PriorProvider(Protocol):
    """Produces the per-view priors of a capture."""

    name: str

    def priors(self, capture: Capture) -> list[ViewPrior]:
        """The priors in W; raise :class:`RegistrationError` when there are none to give."""
        ...


class CapturePriors:
    """The priors the capture carries (from an external mesh-recovery service or the simulator)."""

    name = "capture"

    def priors(self, capture: Capture) -> list[ViewPrior]:
        if not capture.priors:
            raise RegistrationError("the capture carries no priors; use the 'pointcloud' prior provider")
        out = []
        for p in capture.priors:
            unknown = sorted(set(p.part_names) - set(PART_INDEX))
            if unknown:
                raise RegistrationError(
                    f"prior of view {p.view!r} uses body parts PIPG does not know: {', '.join(unknown)} "
                    f"(expected the names of pipeline.body.PART_NAMES)"
                )
            remap = np.array([PART_INDEX[n] for n in p.part_names])
            view = capture.view(p.view)
            T = view.T_world_camera
            joints = np.full((len(JOINT_NAMES), 3), np.nan)
            for name, xyz in zip(p.joint_names, np.asarray(p.joints, np.float64)):
                if name in JOINT_NAMES:
                    joints[JOINT_NAMES.index(name)] = transform_points(T, xyz[None])[0]
            out.append(
                ViewPrior(
                    view=p.view,
                    vertices=transform_points(T, np.asarray(p.vertices, np.float64)),
                    faces=np.asarray(p.faces, np.int64),
                    part_labels=remap[np.asarray(p.part_labels)],
                    joints=joints,
                    optical_axis=view.optical_axis,
                    camera_center=T[:3, 3].copy(),
                    source=p.source,
                )
            )
        return out
