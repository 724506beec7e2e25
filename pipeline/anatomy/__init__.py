"""Thoracic skeleton and bony landmarks fitted to a registered body.

``fit_thoracic_skeleton(body)`` returns a :class:`ThoracicSkeleton` (named
landmarks, bone polylines and the thorax frame in W). The embedded backend,
:class:`ParametricThorax`, builds the thorax from published adult proportions
scaled and posed by the body's joints and trunk surface; a SKEL backend can
implement :class:`SkeletonBackend` later.

The default backend is picked here, not in :mod:`pipeline.anatomy.skeleton`: the
parametric backend is built on that module's types and names, so the interface
importing it back would be an import cycle.
"""

from __future__ import annotations

from pipeline.anatomy.parametric import ParametricThorax
from pipeline.anatomy.skeleton import (
    ICS_SPACES,
    LINES,
    REQUIRED_LANDMARKS,
    SIDES,
    AnatomyError,
    SkeletonBackend,
    ThoracicSkeleton,
    ics_name,
)
from pipeline.anatomy.surface import BodySurface, body_surface
from pipeline.body import PosedBody


def fit_thoracic_skeleton(body: PosedBody, backend: SkeletonBackend | None = None) -> ThoracicSkeleton:
    """Fit the thoracic skeleton to a registered body.

    Args:
        body: The fitted body in W (any body model with the canonical joints and part labels).
        backend: How to fit; default :class:`~pipeline.anatomy.parametric.ParametricThorax`.

    Raises:
        AnatomyError: when the body lacks the trunk surface or the joints the fit needs.
    """
    return (ParametricThorax() if backend is None else backend).fit(body)


__all__ = [
    "AnatomyError",
    "BodySurface",
    "ICS_SPACES",
    "LINES",
    "ParametricThorax",
    "REQUIRED_LANDMARKS",
    "SIDES",
    "SkeletonBackend",
    "ThoracicSkeleton",
    "body_surface",
    "fit_thoracic_skeleton",
    "ics_name",
]
