"""The thoracic skeleton result type, its names and its ``skeleton.json`` form.

A :class:`ThoracicSkeleton` is what the registration hands to the guidance and
stores as ``skeleton.json``: named bony landmarks, bone polylines for display
and the thorax frame, all in W. Which backend produced it (our parametric
model, or SKEL once its licensed files are installed) is recorded but does not
change the type, so guidance never depends on the backend.

Names (see :func:`ics_name`):

- landmarks: ``jugular_notch``, ``manubrium``, ``sternal_angle``, ``sternal_body``,
  ``xiphisternal_joint``, ``xiphoid`` (tip), ``subxiphoid``, ``pmi``, ``thorax_centre``
  (a point on the thoracic long axis at the sternal angle's level),
  ``{side}_sternoclavicular``, ``{side}_acromion`` (lateral end of the clavicle, the point of the
  shoulder), ``{side}_shoulder`` (glenohumeral centre, the body's joint),
  ``{side}_axilla``, ``{side}_costal_margin_lowest``, ``t1`` … ``t12`` (vertebral-body
  centres), ``ics{k}_{side}_{line}`` for k = 2…7 and every line of :data:`LINES`, and
  ``lung_border_{side}_{line}`` for the lines of the lower lung border;
- lines (polylines): ``sternum`` (midline, notch to xiphoid tip), ``sternum_outline``,
  ``rib_{side}_{k}`` (k = 1…12, bony rib), ``cartilage_{side}_{k}`` (k = 1…10),
  ``costal_margin_{side}``, ``clavicle_{side}``, ``spine`` (T1…T12), ``thoracic_axis`` (the
  cage's long axis, along the trunk), and on the skin ``midline`` and ``{side}_{line}``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Protocol

import numpy as np

from pipeline.body import PosedBody
from pipeline.errors import PipgError
from pipeline.geometry import NotRigidError, check_rigid

SKELETON_FORMAT = "pipg-skeleton"
SKELETON_VERSION = 1

#: Sides in the patient's sense; "left" is +x of the thorax frame.
SIDES: tuple[str, ...] = ("left", "right")
#: Vertical reference lines of the chest wall, medial to lateral.
LINES: tuple[str, ...] = (
    "sternal_border",
    "parasternal",
    "midclavicular",
    "anterior_axillary",
    "midaxillary",
    "posterior_axillary",
)
#: Intercostal spaces that get named points on every line.
ICS_SPACES: tuple[int, ...] = (2, 3, 4, 5, 6, 7)
#: Landmarks every backend must provide.
REQUIRED_LANDMARKS: tuple[str, ...] = (
    "jugular_notch",
    "sternal_angle",
    "xiphisternal_joint",
    "xiphoid",
    "subxiphoid",
    "pmi",
    "thorax_centre",
    "left_shoulder",
    "right_shoulder",
)


class AnatomyError(PipgError, ValueError):
    """A skeleton cannot be fitted to this body, or a stored skeleton is malformed."""


def ics_name(space: int, side: str, line: str) -> str:
    """Name of the point of intercostal space ``space`` on ``line`` of ``side``, e.g. ``ics4_left_parasternal``."""
    return f"ics{space}_{side}_{line}"


def side_sign(side: str) -> float:
    """+1 for the patient's left (thorax +x), -1 for the right."""
    if side not in SIDES:
        raise AnatomyError(f"unknown side {side!r}; use one of {', '.join(SIDES)}")
    return 1.0 if side == "left" else -1.0


def _frozen(a: Any, polyline: bool, what: str) -> np.ndarray:
    """A read-only float64 copy of a (3,) point or an (N,3) polyline, validated."""
    try:
        arr = np.array(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise AnatomyError(f"{what} is not numeric") from None
    if not polyline and arr.shape != (3,):
        raise AnatomyError(f"{what} must be a 3-vector, got shape {arr.shape}")
    if polyline and (arr.ndim != 2 or arr.shape[1] != 3 or len(arr) < 2):
        raise AnatomyError(f"{what} must be an (N,3) polyline with N >= 2, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise AnatomyError(f"{what} has non-finite coordinates")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class ThoracicSkeleton:
    """A fitted thoracic skeleton in W.

    Attributes:
        landmarks: name -> (3,) float64 point in W (bony landmarks lie on the bone or, for the
            intercostal points, on the outer surface of the rib cage; guidance projects them to the skin).
        lines: name -> (N,3) float64 polyline in W (bones, and reference lines on the skin).
        T_world_thorax: (4,4) thorax frame: origin at the sternal angle (anterior surface of the sternum),
            x toward the patient's left, y cranial along the sternum, z anterior (the outward normal of
            the chest wall over the sternum); right-handed. Maps thorax coordinates to W.
        backend: Name of the backend that fitted it (``"parametric"``, later ``"skel"``).
        measurements: Named scalars of the fit (metres), e.g. ``sternum_length``, ``scale``.
        normals: landmark name -> (3,) outward thoracic normal in W: the rib cage's outward normal
            at the landmark, perpendicular to the thoracic long axis (the paper's n̂(p)). Landmarks
            without one fall back to the radial direction from the long axis (:meth:`normal_of`).
    """

    landmarks: Mapping[str, np.ndarray]
    lines: Mapping[str, np.ndarray]
    T_world_thorax: np.ndarray
    backend: str = "parametric"
    measurements: Mapping[str, float] = field(default_factory=dict)
    normals: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        lm = {str(k): _frozen(v, False, f"landmark {k!r}") for k, v in dict(self.landmarks).items()}
        ln = {str(k): _frozen(v, True, f"line {k!r}") for k, v in dict(self.lines).items()}
        missing = [n for n in REQUIRED_LANDMARKS if n not in lm]
        if missing:
            raise AnatomyError(f"skeleton lacks the landmarks {', '.join(missing)}")
        try:
            T = check_rigid(self.T_world_thorax, "T_world_thorax")
        except NotRigidError as e:
            raise AnatomyError(str(e)) from None
        nm = {}
        for k, v in dict(self.normals).items():
            if k not in lm:
                raise AnatomyError(f"normal given for unknown landmark {k!r}")
            n = _frozen(v, False, f"normal {k!r}")
            if abs(np.linalg.norm(n) - 1.0) > 1e-6:
                raise AnatomyError(f"normal {k!r} is not a unit vector")
            nm[str(k)] = n
        T.setflags(write=False)
        object.__setattr__(self, "normals", MappingProxyType(nm))
        object.__setattr__(self, "landmarks", MappingProxyType(lm))
        object.__setattr__(self, "lines", MappingProxyType(ln))
        object.__setattr__(self, "T_world_thorax", T)
        object.__setattr__(
            self, "measurements", MappingProxyType({str(k): float(v) for k, v in dict(self.measurements).items()})
        )

    # Thorax axes in W, for readability at call sites.
    @property
    def left(self) -> np.ndarray:
        """(3,) the patient's left in W (thorax +x)."""
        return self.T_world_thorax[:3, 0].copy()

    @property
    def cranial(self) -> np.ndarray:
        """(3,) cranial along the sternum in W (thorax +y)."""
        return self.T_world_thorax[:3, 1].copy()

    @property
    def anterior(self) -> np.ndarray:
        """(3,) outward chest normal in W (thorax +z)."""
        return self.T_world_thorax[:3, 2].copy()

    def to_thorax(self, points: np.ndarray) -> np.ndarray:
        """(N,3) or (3,) points in W -> the same in thorax coordinates."""
        T = self.T_world_thorax
        return (np.asarray(points, dtype=np.float64) - T[:3, 3]) @ T[:3, :3]

    def long_axis(self) -> tuple[np.ndarray, np.ndarray]:
        """A point (3,) and the cranial unit direction (3,) of the thoracic long axis in W.

        The ``thoracic_axis`` line when the backend provides one (the cage's axis, along the trunk),
        else the line through ``thorax_centre`` along thorax +y.
        """
        ax = self.lines.get("thoracic_axis")
        if ax is not None:
            d = ax[-1] - ax[0]
            d = d / np.linalg.norm(d)
            return ax[0], (d if d @ self.cranial >= 0 else -d)
        return self.landmarks["thorax_centre"], self.cranial

    def outward_normal(self, point: np.ndarray) -> np.ndarray:
        """(3,) outward thoracic normal at a W point: from the thoracic long axis to the point,
        perpendicular to the axis (the paper's n̂(p))."""
        c, y = self.long_axis()
        v = np.asarray(point, dtype=np.float64) - c
        v = v - (v @ y) * y
        n = np.linalg.norm(v)
        return v / n if n > 1e-9 else self.anterior

    def normal_of(self, name: str) -> np.ndarray:
        """(3,) outward thoracic normal at landmark ``name``: the backend's cage normal, else radial."""
        n = self.normals.get(name)
        return n.copy() if n is not None else self.outward_normal(self.landmarks[name])

    def axis_point(self, point: np.ndarray) -> np.ndarray:
        """(3,) the point of the thoracic long axis at the same level as ``point`` (W)."""
        c, y = self.long_axis()
        return c + ((np.asarray(point, dtype=np.float64) - c) @ y) * y

    def to_json(self) -> dict[str, Any]:
        """The ``skeleton.json`` of a registration result (plain lists, metres, W)."""
        return {
            "format": SKELETON_FORMAT,
            "version": SKELETON_VERSION,
            "backend": self.backend,
            "frame": "W",
            "T_world_thorax": self.T_world_thorax.tolist(),
            "landmarks": {k: v.tolist() for k, v in self.landmarks.items()},
            "lines": {k: v.tolist() for k, v in self.lines.items()},
            "measurements": dict(self.measurements),
            "normals": {k: v.tolist() for k, v in self.normals.items()},
        }

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> ThoracicSkeleton:
        """Inverse of :meth:`to_json`.

        Raises:
            AnatomyError: when ``d`` is not a skeleton.json of a supported version.
        """
        if not isinstance(d, Mapping):
            raise AnatomyError("skeleton.json must hold a JSON object")
        if d.get("format") != SKELETON_FORMAT:
            raise AnatomyError(f"not a skeleton.json (format {d.get('format')!r}, expected {SKELETON_FORMAT!r})")
        if d.get("version") != SKELETON_VERSION:
            raise AnatomyError(
                f"unsupported skeleton.json version {d.get('version')!r} (this PIPG reads {SKELETON_VERSION})"
            )
        try:
            return ThoracicSkeleton(
                landmarks=dict(d["landmarks"]),
                lines=dict(d["lines"]),
                T_world_thorax=np.asarray(d["T_world_thorax"], dtype=np.float64),
                backend=str(d.get("backend", "unknown")),
                measurements=dict(d.get("measurements", {})),
                normals=dict(d.get("normals", {})),
            )
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, AnatomyError):
                raise
            raise AnatomyError(f"skeleton.json is malformed ({e})") from None


class SkeletonBackend(Protocol):
    """A way to fit a :class:`ThoracicSkeleton` to a posed body.

    The parametric backend is the embedded default; a SKEL backend (licensed model files) can
    implement the same method and be passed to :func:`pipeline.anatomy.fit_thoracic_skeleton`.
    """

    name: str

    def fit(self, body: PosedBody) -> ThoracicSkeleton:
        """The skeleton of ``body`` (vertices, joints and part labels in W)."""
        ...
