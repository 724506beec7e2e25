"""The registration result and its on-disk format (docs/conventions.md, "Registration result").

A result directory holds ``result.json`` (body model and parameters, posture,
per-stage timings, ICP offsets, residuals, configuration), ``mesh.ply`` (the
fitted body in W), ``labels.npz`` (per-point part labels, orphan vertex ids,
per-vertex part labels), ``skeleton.json`` and ``targets.json``. It is written
atomically and read back by the backend and the console.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import trimesh

from pipeline.anatomy import ThoracicSkeleton
from pipeline.atomic import replace_atomically, staging_directory
from pipeline.body import JOINT_NAMES, PART_NAMES, BodyParams, PosedBody
from pipeline.errors import PipgError
from pipeline.guidance import ProbeTarget, targets_from_json, targets_to_json
from pipeline.jsonsafe import json_safe
from pipeline.registration.icp import ViewICP
from pipeline.spec import RESULT_FILES

FORMAT_NAME = "pipg-registration"
FORMAT_VERSION = 1
FILES = RESULT_FILES  # the light spec's names (the service serves only these)


class ResultError(PipgError):
    """A registration result on disk is missing or malformed."""


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """A registered patient and the guidance derived from it.

    Attributes:
        body_model: Name of the fitted body model.
        params: Fitted parameters (BodyParams of ``body_model``).
        body: The fitted body in W.
        posture: The posture the guidance was made for.
        skeleton: Thoracic skeleton and landmarks in W.
        targets: One proposed probe pose per offered scan plane.
        point_labels: (N,) body part per capture point (-1 unlabelled).
        orphans: Fused-prior vertex ids no point claimed.
        icp: Per view: the depth offset δ (m), convergence figures, and whether the view was used.
        residuals: Distance statistics of the labelled points to the fitted surface (m).
        timings: Seconds per stage.
        config: The RegistrationConfig, as JSON.
        warnings: Things a user should know about this result.
        simulation: Whether the capture was simulated.
        quality: The quality gate's verdict as JSON (``ok``, ``reasons`` and the measured terms;
            see :mod:`pipeline.registration.quality`), None when not assessed (rgb_only mode).
    """

    body_model: str
    params: BodyParams
    body: PosedBody
    posture: str
    skeleton: ThoracicSkeleton
    targets: tuple[ProbeTarget, ...]
    point_labels: np.ndarray
    orphans: np.ndarray
    icp: dict[str, ViewICP]
    residuals: dict[str, float]
    timings: dict[str, float]
    config: dict[str, Any]
    warnings: list[str] = field(default_factory=list)
    simulation: bool = False
    quality: dict[str, Any] | None = None

    @property
    def total_seconds(self) -> float:
        return float(sum(self.timings.values()))

    def target(self, plane: str) -> ProbeTarget:
        for t in self.targets:
            if t.plane == plane:
                return t
        raise KeyError(plane)

    def summary(self) -> dict[str, Any]:
        """The ``result.json`` document."""
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "simulation": self.simulation,
            "body_model": self.body_model,
            "body_params": self.params.to_json(),
            "shape": self.body.shape,
            "joints": {n: self.body.joints[i].tolist() for i, n in enumerate(JOINT_NAMES)},
            "posture": self.posture,
            "timings_s": self.timings,
            "total_s": self.total_seconds,
            "icp": {view: entry.to_json() for view, entry in self.icp.items()},
            "residuals_m": self.residuals,
            "orphans": int(len(self.orphans)),
            "labelled_points": int(np.sum(self.point_labels >= 0)),
            "planes": [t.plane for t in self.targets],
            "warnings": self.warnings,
            "quality": self.quality,
            "config": self.config,
        }

    def save(self, path: str | os.PathLike[str], overwrite: bool = False) -> Path:
        """Write the result directory atomically (an existing empty directory is filled)."""
        dest = Path(path)
        if dest.exists() and any(dest.iterdir()) and not overwrite:
            raise ResultError(f"{dest} already exists and is not empty (pass overwrite to replace it)")
        dest.parent.mkdir(parents=True, exist_ok=True)
        with staging_directory(dest) as tmp:
            (tmp / "result.json").write_text(json.dumps(json_safe(self.summary()), indent=1, allow_nan=False))
            self.body.trimesh().export(tmp / "mesh.ply")
            np.savez_compressed(
                tmp / "labels.npz",
                point_labels=self.point_labels.astype(np.int16),
                orphans=self.orphans.astype(np.int32),
                vertex_part_labels=self.body.part_labels.astype(np.int16),
                part_names=np.array(PART_NAMES),
            )
            (tmp / "skeleton.json").write_text(json.dumps(self.skeleton.to_json()))
            (tmp / "targets.json").write_text(json.dumps(targets_to_json(self.targets), indent=1))
            replace_atomically(tmp, dest)
        return dest

    @staticmethod
    def load(path: str | os.PathLike[str]) -> RegistrationResult:
        """Read a result directory.

        Raises:
            ResultError: naming the missing or malformed file.
        """
        root = Path(path)
        missing = [f for f in FILES if not (root / f).is_file()]
        if missing:
            raise ResultError(f"{root}: not a registration result (missing {', '.join(missing)})")
        try:
            summary = json.loads((root / "result.json").read_text())
            if summary.get("format") != FORMAT_NAME:
                raise ResultError(f"{root / 'result.json'}: not a {FORMAT_NAME} file")
            # force="mesh" makes it a Trimesh; trimesh annotates load() as returning any Geometry.
            mesh = cast(trimesh.Trimesh, trimesh.load(root / "mesh.ply", process=False, force="mesh"))
            with np.load(root / "labels.npz") as z:
                labels = {k: z[k] for k in z.files}
            skeleton = ThoracicSkeleton.from_json(json.loads((root / "skeleton.json").read_text()))
            targets = targets_from_json(json.loads((root / "targets.json").read_text()))
            joints = np.array([summary["joints"][n] for n in JOINT_NAMES], dtype=np.float64)
            icp = {str(view): ViewICP.from_json(entry) for view, entry in summary.get("icp", {}).items()}
        except ResultError:
            raise
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ResultError(f"{root}: unreadable registration result ({type(e).__name__}: {e})") from None
        body = PosedBody(
            vertices=np.asarray(mesh.vertices, np.float64),
            faces=np.asarray(mesh.faces, np.int64),
            part_labels=labels["vertex_part_labels"].astype(np.int64),
            joints=joints,
            model_name=summary["body_model"],
            shape=dict(summary.get("shape", {})),
        )
        return RegistrationResult(
            body_model=summary["body_model"],
            params=BodyParams.from_json(summary["body_params"]),
            body=body,
            posture=summary["posture"],
            skeleton=skeleton,
            targets=targets,
            point_labels=labels["point_labels"].astype(np.int64),
            orphans=labels["orphans"].astype(np.int64),
            icp=icp,
            residuals=summary.get("residuals_m", {}),
            timings=summary.get("timings_s", {}),
            config=summary.get("config", {}),
            warnings=list(summary.get("warnings", [])),
            simulation=bool(summary.get("simulation", False)),
            quality=summary.get("quality"),
        )


def load_result(path: str | os.PathLike[str]) -> RegistrationResult:
    """Read a registration result directory (see :meth:`RegistrationResult.load`)."""
    return RegistrationResult.load(path)


__all__ = ["FILES", "RegistrationResult", "ResultError", "load_result"]
