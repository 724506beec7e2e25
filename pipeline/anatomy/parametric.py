"""The embedded thoracic skeleton: adult proportions fitted to a posed body's joints and trunk surface.

SKEL's model files need a licence registration, so the default backend builds
the thorax from published adult proportions (:mod:`pipeline.anatomy.proportions`)
and the body itself. It reads only what every body model has: the canonical
joints (spine, thorax, neck, collars, shoulders, hips) and the trunk surface
(faces labelled upper/lower torso and neck). It never reads a model's internals,
so it works the same for Anny, SMPL-X or a scan, in any posture.

How it fits (all rays are cast from inside the chest out to the skin):

1. Axes from the joints: cranial from the spine joint to the neck joint, left from
   the right to the left shoulder; an axis through the thorax joint.
2. The anterior midline skin profile gives the **jugular notch** (the deepest point of
   the neck–chest concavity between the collar and neck joints) and, offset inward
   by the presternal soft tissue, the **sternum** curve. The notch-to-hip-joints
   distance scales the sex-specific sternal lengths; manubrium, sternal angle,
   body, xiphisternal joint and xiphoid tip are laid off along the curve by arc length.
3. The frame is refined: y along the fitted sternum, z the mean outward skin normal
   over the sternum, x = y × z; steps 2–3 repeat until stable.
4. The vertebral levels are laid out so that the notch is at T2/T3, the sternal
   angle at T4/T5 and the xiphisternal joint at T9; ribs, cartilages and the costal
   margin follow from their levels on an elliptic cage whose anterior, posterior and
   lateral semi-axes come from the skin (minus soft-tissue depth) at every level.
5. Intercostal points are midway between adjacent ribs where they cross each vertical
   line; the midclavicular line is the clavicle's midpoint.

Everything is computed in "axis coordinates" (X left, S cranial, Z anterior; the
thorax frame's axes with origin at the thorax joint) and mapped to W at the end.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from pipeline.anatomy import proportions as P
from pipeline.anatomy.skeleton import ICS_SPACES, LINES, SIDES, AnatomyError, ThoracicSkeleton, ics_name
from pipeline.anatomy.surface import BodySurface, body_surface
from pipeline.body import JOINT_NAMES, PosedBody
from pipeline.geometry import make_transform, normalize

#: Joints the fit reads.
REQUIRED_JOINTS = (
    "spine",
    "thorax",
    "neck",
    "left_collar",
    "right_collar",
    "left_shoulder",
    "right_shoulder",
    "left_hip",
    "right_hip",
)

_STEP = 0.005  # m between profile levels
_MAX_RAY = 0.45  # m: hits farther from the axis are not this chest
_MAX_SKIN_SLOPE = 1.0  # |dZ/dS| of the midline skin used to place the sternum under it (45°)
_MAX_TISSUE = 0.12  # m: a non-trunk hit farther than this beyond a cage point is not its skin


#: A quadratic Bézier curve's control points (p0, p1, p2), each (2,).
_Bezier = tuple[np.ndarray, np.ndarray, np.ndarray]


def _bezier(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N,2) points of a quadratic Bézier curve at parameters (N,)."""
    u = np.asarray(u, dtype=np.float64)[:, None]
    return (1 - u) ** 2 * p0 + 2 * (1 - u) * u * p1 + u**2 * p2


class _LevelMap:
    """Vertebral level ℓ <-> cranial coordinate S, through three sternal anchors.

    Levels are mapped through the "nominal" spine (cumulative relative level heights, so lower
    vertebrae are taller) and S is piecewise linear in it: one segment notch -> sternal angle,
    one sternal angle -> xiphisternal joint, each extrapolated beyond its end.
    """

    def __init__(self, anchor_levels: tuple[float, float, float], anchor_s: tuple[float, float, float]):
        self._lk = 0.5 + np.arange(len(P.LEVEL_HEIGHT_RATIO) + 1)
        self._pk = np.concatenate([[0.0], np.cumsum(P.LEVEL_HEIGHT_RATIO)])
        self.pa = self.nominal(np.asarray(anchor_levels))
        self.sa = np.asarray(anchor_s, dtype=np.float64)
        self.beta = np.array(
            [
                (self.sa[1] - self.sa[0]) / (self.pa[1] - self.pa[0]),
                (self.sa[2] - self.sa[1]) / (self.pa[2] - self.pa[1]),
            ]
        )
        if not (self.beta < 0).all():
            raise AnatomyError(
                "the fitted sternum does not run caudally from the jugular notch; is the body's trunk complete?"
            )

    def nominal(self, level: np.ndarray) -> np.ndarray:
        level = np.asarray(level, dtype=np.float64)
        out = np.interp(level, self._lk, self._pk)
        lo, hi = level < self._lk[0], level > self._lk[-1]
        out = np.where(lo, self._pk[0] + (level - self._lk[0]) * P.LEVEL_HEIGHT_RATIO[0], out)
        return np.where(hi, self._pk[-1] + (level - self._lk[-1]) * P.LEVEL_HEIGHT_RATIO[-1], out)

    def _nominal_inv(self, p: np.ndarray) -> np.ndarray:
        out = np.interp(p, self._pk, self._lk)
        lo, hi = p < self._pk[0], p > self._pk[-1]
        out = np.where(lo, self._lk[0] + (p - self._pk[0]) / P.LEVEL_HEIGHT_RATIO[0], out)
        return np.where(hi, self._lk[-1] + (p - self._pk[-1]) / P.LEVEL_HEIGHT_RATIO[-1], out)

    def s(self, level: np.ndarray | float) -> np.ndarray:
        """Cranial coordinate S (m) of levels (same shape)."""
        p = self.nominal(np.asarray(level, dtype=np.float64))
        upper = self.sa[0] + (p - self.pa[0]) * self.beta[0]
        lower = self.sa[1] + (p - self.pa[1]) * self.beta[1]
        return np.where(p < self.pa[1], upper, lower)

    def level(self, s: np.ndarray | float) -> np.ndarray:
        """Vertebral level of cranial coordinates S (same shape)."""
        s = np.asarray(s, dtype=np.float64)
        p = np.where(
            s > self.sa[1], self.pa[0] + (s - self.sa[0]) / self.beta[0], self.pa[1] + (s - self.sa[1]) / self.beta[1]
        )
        return self._nominal_inv(p)


@dataclass
class _Profile:
    """Midline skin profile along the current axis: distances from the axis to the skin at levels S."""

    s: np.ndarray  # (K,) ascending
    ant: np.ndarray  # (K,) anterior skin distance (filled where the ray missed)
    post: np.ndarray  # (K,) posterior skin distance

    def at(self, which: np.ndarray, s: np.ndarray | float) -> np.ndarray:
        return np.interp(s, self.s, which)


class ParametricThorax:
    """The embedded :class:`~pipeline.anatomy.skeleton.SkeletonBackend`: adult proportions fitted to the body.

    Args:
        iterations: Refinements of the thorax frame (2 converge to well under a degree on Anny).
    """

    name = "parametric"

    def __init__(self, iterations: int = 2):
        self.iterations = iterations

    def fit(self, body: PosedBody) -> ThoracicSkeleton:
        """The skeleton of ``body``; see the module docstring for the method.

        Raises:
            AnatomyError: when the body lacks the joints or the trunk surface the fit needs.
        """
        return _Fit(body, self.iterations).run()


class _Fit:
    def __init__(self, body: PosedBody, iterations: int):
        joints = np.asarray(body.joints, dtype=np.float64)
        if (
            joints.shape != (len(JOINT_NAMES), 3)
            or not np.isfinite(joints[[JOINT_NAMES.index(n) for n in REQUIRED_JOINTS]]).all()
        ):
            raise AnatomyError(f"the body needs finite joints {', '.join(REQUIRED_JOINTS)} in JOINT_NAMES order")
        self.J = {n: joints[JOINT_NAMES.index(n)] for n in REQUIRED_JOINTS}
        self.surf: BodySurface = body_surface(body)
        if len(self.surf.mesh.faces) == 0:
            raise AnatomyError("the body has no trunk faces (part labels upper_torso/lower_torso/neck)")
        self.iterations = iterations
        self.gender = P.gender_of(body.shape)
        self.fat = P.adiposity_of(body.shape)
        self.t_sternum = P.PRESTERNAL_DEPTH * self.fat
        self.t_lateral = P.LATERAL_WALL_DEPTH * self.fat
        self.t_back = P.POSTERIOR_WALL_DEPTH * self.fat
        # The cage frame R (rays, levels, cross-sections): y along the trunk (spine -> neck joints),
        # x from the shoulders and later from the chest wall. The thorax frame Rt (the output) is
        # aligned with the sternum instead, which leans ~20° back from the trunk axis.
        y = normalize(self.J["neck"] - self.J["spine"])
        x = self.J["left_shoulder"] - self.J["right_shoulder"]
        x = normalize(x - (x @ y) * y)
        if not np.isfinite(x).all() or np.linalg.norm(x) < 0.5 or np.linalg.norm(y) < 0.5:
            raise AnatomyError("the shoulder and spine joints are degenerate (coincident or collinear)")
        self.R = np.stack([x, y, np.cross(x, y)], axis=1)
        self.Rt = self.R.copy()
        # Axis origin: mid-depth of the chest through the thorax joint, so that rays start well inside.
        self.o = self.J["thorax"].copy()
        ant, post = self.cast_axis(np.zeros((2, 3)), np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]))
        if not (np.isfinite(ant) and np.isfinite(post)):
            raise AnatomyError("the thorax joint is not inside the trunk surface (rays from it miss the chest wall)")
        self.o = self.o + 0.5 * (ant - post) * self.R[:, 2]

    # --- frames and rays ------------------------------------------------------------------------

    def to_w(self, u: np.ndarray) -> np.ndarray:
        """Axis coordinates (..., 3) (X left, S cranial, Z anterior) -> W."""
        return self.o + np.asarray(u) @ self.R.T

    def to_axis(self, w: np.ndarray) -> np.ndarray:
        return (np.asarray(w) - self.o) @ self.R

    def cast_axis(
        self, origins: np.ndarray, directions: np.ndarray, max_body: np.ndarray | float | None = None
    ) -> np.ndarray:
        """Distances (N,) from axis-coordinate origins along axis-coordinate directions to the skin (NaN on a miss).

        Trunk faces only, unless ``max_body`` is given: then rays that find no trunk face may end on
        any body face up to that distance (skin of the chest wall labelled as an arm lying on it).
        """
        d = normalize(np.asarray(directions, dtype=np.float64))
        if max_body is None:
            _, dist, _ = self.surf.cast(self.to_w(origins), d @ self.R.T, _MAX_RAY)
            return dist
        return self.surf.cast_skin(self.to_w(origins), d @ self.R.T, _MAX_RAY, max_body)

    def level_of_joint(self, name: str) -> float:
        return float((self.J[name] - self.o) @ self.R[:, 1])

    # --- midline profile, notch and sternum -----------------------------------------------------

    def profile(self) -> _Profile:
        hips = 0.5 * (self.J["left_hip"] + self.J["right_hip"])
        s_lo = float((hips - self.o) @ self.R[:, 1]) + 0.06
        s_hi = self.level_of_joint("neck") + 0.02
        if s_hi - s_lo < 0.15:
            raise AnatomyError("the neck joint is not cranial of the hips along the trunk; cannot place a thorax")
        s = np.arange(s_lo, s_hi, _STEP)
        zeros = np.zeros_like(s)
        origins = np.stack([zeros, s, zeros], axis=1)
        k = len(s)
        dirs = np.concatenate([np.tile([0.0, 0.0, 1.0], (k, 1)), np.tile([0.0, 0.0, -1.0], (k, 1))])
        dist = self.cast_axis(np.concatenate([origins, origins]), dirs)
        ant, post = dist[:k], dist[k:]
        if np.isfinite(ant).mean() < 0.5 or np.isfinite(post).mean() < 0.5:
            raise AnatomyError(
                "rays from the chest axis miss the trunk surface; the body's trunk is open or the joints lie outside it"
            )
        fill = lambda v: np.interp(s, s[np.isfinite(v)], v[np.isfinite(v)])  # noqa: E731
        return _Profile(s=s, ant=fill(ant), post=fill(post))

    def notch(self, prof: _Profile) -> float:
        """Cranial coordinate of the skin's jugular notch: the deepest point of the neck–chest concavity."""
        s_collar = 0.5 * (self.level_of_joint("left_collar") + self.level_of_joint("right_collar"))
        s_neck = self.level_of_joint("neck")
        lo, hi = min(s_collar - 0.03, s_neck - 0.06), s_neck
        r = gaussian_filter1d(prof.ant, 1.0)  # σ = 5 mm
        win = np.flatnonzero((prof.s >= lo) & (prof.s <= hi))
        if len(win) < 3:
            return s_collar + 0.4 * (s_neck - s_collar)
        i = win[np.argmin(r[win])]
        if 0 < i < len(r) - 1:  # parabolic refinement between samples
            a, b, c = r[i - 1], r[i], r[i + 1]
            den = a - 2 * b + c
            off = 0.5 * (a - c) / den if den > 1e-12 else 0.0
            return float(prof.s[i] + np.clip(off, -1, 1) * _STEP)
        return float(prof.s[i])

    def sternum(self, prof: _Profile, s_notch: float):
        """The bony midline curve under the skin, from the notch down, parametrised by arc length.

        Returns:
            A function: arc length (m) from the notch -> (..., 2) (S, Z) in axis coordinates.
        """
        s = prof.s[prof.s <= s_notch][::-1]  # descending from the notch
        s = np.concatenate([[s_notch], s])
        z = gaussian_filter1d(np.interp(s, prof.s, prof.ant), 2.0)  # σ = 1 cm: mesh facets, not anatomy
        z[0] = np.interp(s_notch, prof.s, prof.ant)
        # The bone is smoother than the skin over it (breasts, a fat pad): bound the skin's slope so that
        # the inward offset curve cannot fold back on itself where the skin bends tighter than the offset.
        dz = np.clip(np.gradient(z, s), -_MAX_SKIN_SLOPE, _MAX_SKIN_SLOPE)
        inv = 1.0 / np.sqrt(1.0 + dz**2)
        bs, bz = s + self.t_sternum * dz * inv, z - self.t_sternum * inv  # offset inward along the sagittal normal
        # Descending from the notch, never turning back up: drop the points where the offset curve
        # folds back (tight skin curvature) instead of stacking them into a step that would count as bone.
        keep = np.concatenate([[True], bs[1:] < np.minimum.accumulate(bs)[:-1]])
        bs, bz = bs[keep], bz[keep]
        # Arc length of the bone, whose slope is bounded like the skin's above.
        ds = -np.diff(bs)
        seg = ds * np.sqrt(1.0 + np.minimum(np.abs(np.diff(bz)) / ds, _MAX_SKIN_SLOPE) ** 2)
        arc = np.concatenate([[0.0], np.cumsum(seg)])

        def at(length: np.ndarray | float) -> np.ndarray:
            length = np.asarray(length, dtype=np.float64)
            if np.any(length > arc[-1]):
                raise AnatomyError("the trunk surface ends before the sternum does; is the torso complete?")
            return np.stack([np.interp(length, arc, bs), np.interp(length, arc, bz)], axis=-1)

        return at

    def refine_frame(self, bone_w: np.ndarray, s_js: tuple[float, float]) -> float:
        """Align the thorax frame with the sternum and the chest-wall normal, and the cage frame's
        left axis with it; returns the change of the thorax frame (rad)."""
        c = bone_w - bone_w.mean(axis=0)
        y = np.linalg.svd(c, full_matrices=False)[2][0]
        y = y if y @ self.R[:, 1] > 0 else -y
        s_xs, s_jn = s_js
        ss = np.linspace(s_xs, s_jn - 0.01, 10)
        xs = np.array([-0.03, -0.015, 0.0, 0.015, 0.03])
        X, S = np.meshgrid(xs, ss)
        origins = np.stack([X.ravel(), S.ravel(), np.zeros(X.size)], axis=1)
        _, _, face = self.surf.cast(self.to_w(origins), np.tile(self.R[:, 2], (len(origins), 1)), _MAX_RAY)
        face = face[face >= 0]
        if len(face) < 5:
            raise AnatomyError("rays toward the front of the chest miss the trunk surface")
        n = self.surf.face_normals[face].mean(axis=0)
        z = normalize(n - (n @ y) * y)
        x = np.cross(y, z)
        Rt = np.stack([x, y, z], axis=1)
        change = float(np.arccos(np.clip((np.trace(Rt.T @ self.Rt) - 1) / 2, -1, 1)))
        self.Rt = Rt
        yc = self.R[:, 1]
        xc = normalize(x - (x @ yc) * yc)
        self.R = np.stack([xc, yc, np.cross(xc, yc)], axis=1)
        return change

    # --- the whole fit --------------------------------------------------------------------------

    def run(self) -> ThoracicSkeleton:
        g = self.gender
        hips = 0.5 * (self.J["left_hip"] + self.J["right_hip"])
        for it in range(self.iterations + 1):
            prof = self.profile()
            s_n = self.notch(prof)
            notch_skin = self.to_w(np.array([0.0, s_n, np.interp(s_n, prof.s, prof.ant)]))
            d_hips = float(np.linalg.norm(notch_skin - hips))
            scale = P.trunk_scale(d_hips, g)
            m_len = P.sex_blend(P.MANUBRIUM_LENGTH, g) * scale
            b_len = P.sex_blend(P.STERNAL_BODY_LENGTH, g) * scale
            x_len = P.sex_blend(P.XIPHOID_LENGTH, g) * scale
            along = self.sternum(prof, s_n)
            if it == self.iterations:
                break
            ls = np.linspace(0.0, m_len + b_len, 12)
            sz = along(ls)
            bone = self.to_w(np.stack([np.zeros(len(ls)), sz[:, 0], sz[:, 1]], axis=1))
            self.refine_frame(bone, (float(sz[-1, 0]), float(sz[0, 0])))

        names = [
            "jugular_notch",
            "manubrium",
            "sternal_angle",
            "sternal_body",
            "xiphisternal_joint",
            "xiphoid",
            "subxiphoid",
        ]
        arcs = np.array(
            [
                0.0,
                m_len / 2,
                m_len,
                m_len + b_len / 2,
                m_len + b_len,
                m_len + b_len + x_len,
                m_len + b_len + x_len + P.SUBXIPHOID_BELOW_TIP * scale,
            ]
        )
        sz = along(arcs)
        st = {n: np.array([0.0, a, b]) for n, (a, b) in zip(names, sz, strict=True)}
        s_jn, s_sa, s_xs = st["jugular_notch"][1], st["sternal_angle"][1], st["xiphisternal_joint"][1]
        lv = _LevelMap((P.LEVEL_JUGULAR_NOTCH, P.LEVEL_STERNAL_ANGLE, P.LEVEL_XIPHISTERNAL), (s_jn, s_sa, s_xs))
        return _Builder(self, prof, lv, st, along, dict(scale=scale, m=m_len, b=b_len, x=x_len, d_hips=d_hips)).build()


class _Builder:
    """Lays out cage, spine, cartilages, clavicles and lines once the sternum and levels are known."""

    def __init__(self, fit: _Fit, prof: _Profile, lv: _LevelMap, st: dict, along: Callable, m: dict):
        self.f, self.prof, self.lv, self.st, self.along, self.m = fit, prof, lv, st, along, m
        self.scale = m["scale"]
        g = fit.gender
        s_sa = st["sternal_angle"][1]
        sel = (prof.s <= st["jugular_notch"][1]) & (prof.s >= st["xiphisternal_joint"][1])
        sel = sel if sel.sum() >= 2 else np.ones_like(sel)
        # Centre depth of the cage cross-sections: mid-depth of the chest over the sternum.
        self.zc = float(np.mean(0.5 * (prof.ant[sel] - prof.post[sel])))
        self.w_man = 0.5 * P.sex_blend(P.MANUBRIUM_WIDTH, g) * self.scale
        self.w_body = 0.5 * P.sex_blend(P.STERNAL_BODY_WIDTH, g) * self.scale
        self.w_xiph = 0.5 * P.XIPHOID_WIDTH * self.scale
        # Midclavicular lines (clavicle midpoints), then the lateral semi-axes per side.
        self.clavicles = {side: self.clavicle(side) for side in SIDES}
        self.x_mcl = {side: 0.5 * abs(c[0, 0] + c[-1, 0]) for side, c in self.clavicles.items()}
        self.a_max = {side: self._cage_half_width(side) for side in SIDES}
        self.chest_depth = float(prof.at(prof.ant, s_sa) + prof.at(prof.post, s_sa))

    # --- cage geometry --------------------------------------------------------------------------

    def _cage_half_width(self, side: str) -> float:
        sign = 1.0 if side == "left" else -1.0
        levels = np.arange(P.CAGE_WIDTH_MEASURE_LEVELS[0], P.CAGE_WIDTH_MEASURE_LEVELS[1] + 1e-9, 0.5)
        s = self.lv.s(levels)
        origins = np.stack([np.zeros_like(s), s, np.full_like(s, self.zc)], axis=1)
        # An arm held away from the trunk lies beyond the shoulder joint; one lying on the chest does not.
        shoulder = abs(float(self.f.to_axis(self.f.J[f"{side}_shoulder"])[0]))
        r = self.f.cast_axis(origins, np.tile([sign, 0.0, 0.0], (len(s), 1)), max_body=shoulder)
        est = (r - self.f.t_lateral) / P.cage_width_fraction(levels)
        est = est[np.isfinite(est) & (est > 0.05)]
        # The skin can hide the chest wall (an arm lying on it, thick tissue): never narrower than the
        # clavicles imply, nor wider than the shoulders.
        lower = P.CAGE_HALF_WIDTH_PER_MCL * self.x_mcl[side]
        return float(np.clip(np.median(est) if len(est) else lower, lower, max(lower, shoulder)))

    def a(self, side: str, s: np.ndarray) -> np.ndarray:
        return self.a_max[side] * P.cage_width_fraction(self.lv.level(s))

    def b_ant(self, s: float | np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        s_jn, s_xs = self.st["jugular_notch"][1], self.st["xiphisternal_joint"][1]
        bone = np.interp(s, self.prof.s, self.prof.ant) - self.f.t_sternum - self.zc
        b_xs = float(np.interp(s_xs, self.prof.s, self.prof.ant)) - self.f.t_sternum - self.zc
        b_jn = float(np.interp(s_jn, self.prof.s, self.prof.ant)) - self.f.t_sternum - self.zc
        out = np.where(s < s_xs, np.minimum(bone, b_xs), bone)
        out = np.where(s > s_jn, b_jn, out)
        return np.maximum(out, 0.03)

    def b_post(self, s: float | np.ndarray) -> np.ndarray:
        return np.maximum(self.zc + np.interp(s, self.prof.s, self.prof.post) - self.f.t_back, 0.03)

    # The cross-section at level S: |x/a|^p + |(z - zc)/b|^p = 1, with the anterior half (θ <= 90°) a
    # superellipse (p = CAGE_ANTERIOR_EXPONENT: the front of the cage is flatter than an ellipse) and
    # the posterior half an ellipse. θ is the superellipse's parameter: 0 anterior midline, π posterior.

    @staticmethod
    def _exponent(theta: float | np.ndarray) -> np.ndarray:
        return np.where(np.asarray(theta) <= np.pi / 2, P.CAGE_ANTERIOR_EXPONENT, 2.0)

    def cage(self, side: str, theta: float | np.ndarray, s: float | np.ndarray) -> np.ndarray:
        """(N,3) axis coordinates of the cage surface at parameters θ and levels S."""
        theta, s = np.broadcast_arrays(np.asarray(theta, float), np.asarray(s, float))
        sign = 1.0 if side == "left" else -1.0
        e = 2.0 / self._exponent(theta)
        x = sign * self.a(side, s) * np.abs(np.sin(theta)) ** e
        b = np.where(theta <= np.pi / 2, self.b_ant(s), self.b_post(s))
        c = np.cos(theta)
        return np.stack([x, s, self.zc + b * np.sign(c) * np.abs(c) ** e], axis=-1)

    def cage_normal(self, side: str, theta: float, s: float) -> np.ndarray:
        """(3,) outward normal (axis coordinates) of the cage cross-section at θ, S; no S component."""
        sign = 1.0 if side == "left" else -1.0
        p = float(self._exponent(theta))
        b = float(self.b_ant(s) if theta <= np.pi / 2 else self.b_post(s))
        a = float(self.a(side, np.asarray(s)))
        k = 2.0 * (p - 1.0) / p  # gradient of |x/a|^p + |z/b|^p at the parametric point
        c = np.cos(theta)
        return normalize(np.array([sign * abs(np.sin(theta)) ** k / a, 0.0, np.sign(c) * abs(c) ** k / b]))

    def theta_of_x(self, side: str, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Anterior parameter θ of the cage point at lateral distance |x| (inverse of :meth:`cage`)."""
        u = np.clip(np.abs(x) / self.a(side, s), 0.0, 1.0) ** (P.CAGE_ANTERIOR_EXPONENT / 2.0)
        return np.arcsin(np.clip(u, 0.0, 0.999))

    def z_vertebra(self, s: float | np.ndarray) -> np.ndarray:
        post, ant = np.interp(s, self.prof.s, self.prof.post), np.interp(s, self.prof.s, self.prof.ant)
        return -post + P.VERTEBRA_DEPTH_FRACTION * (ant + post)

    def sternal_half_width(self, s: float | np.ndarray) -> np.ndarray:
        st = self.st
        ks = [st["xiphoid"][1], st["xiphisternal_joint"][1], st["sternal_angle"][1], st["jugular_notch"][1]]
        return np.interp(s, ks, [self.w_xiph, self.w_body, self.w_body, self.w_man])

    def clamp_inside(self, pts: np.ndarray) -> np.ndarray:
        """Pull (N,3) axis-coordinate points inside the skin by at least MIN_TISSUE (rays from the axis)."""
        pts = np.array(pts, dtype=np.float64)
        c = np.stack([np.zeros(len(pts)), pts[:, 1], np.full(len(pts), self.zc)], axis=1)
        v = pts - c
        r = np.linalg.norm(v, axis=1)
        ok = r > 1e-6
        dist = np.full(len(pts), np.nan)
        dist[ok] = self.f.cast_axis(c[ok], v[ok], max_body=r[ok] + _MAX_TISSUE)
        limit = dist - P.MIN_TISSUE
        over = np.isfinite(limit) & (r > limit) & (limit > 0)
        pts[over] = c[over] + v[over] * (limit[over] / r[over])[:, None]
        return pts

    # --- ribs, cartilages -----------------------------------------------------------------------

    def _costal_notch_s(self) -> list[float]:
        m, b = self.m["m"], self.m["b"]
        arcs = [P.RIB1_STERNAL_FRACTION * m] + [m + f * b for f in P.COSTAL_NOTCH_FRACTIONS]
        return [float(v) for v in self.along(np.array(arcs))[:, 0]]

    def ribs(self, side: str):
        """Per rib k: bony polyline points, the anterior (θ, S) curve for line crossings, cartilage Bézier."""
        sign = 1.0 if side == "left" else -1.0
        lv, k_s = self.lv, self.scale
        notch_s = self._costal_notch_s()
        bones: dict[int, np.ndarray] = {}
        curves: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # (θ, S) samples
        beziers: dict[int, _Bezier] = {}
        tau = np.linspace(0.0, 1.0, 28)
        for k in range(1, 13):
            l_head = P.RIB_HEAD_LEVEL[k - 1]
            l_angle = l_head + P.RIB_ANGLE_BELOW_HEAD
            th_angle = P.RIB_ANGLE_THETA[k - 1]
            if k <= 10:
                th_end = float(np.arcsin(P.COSTOCHONDRAL_X_PER_WIDTH[k - 1] ** (P.CAGE_ANTERIOR_EXPONENT / 2.0)))
            else:
                th_end = P.FLOATING_TIP_THETA[k - 11]
            l_end = P.RIB_ANTERIOR_LEVEL[k - 1]
            th = th_angle - tau * (th_angle - th_end)
            lvl = l_angle + (l_end - l_angle) * tau**P.RIB_DESCENT_POWER
            s = lv.s(lvl)
            shaft = self.cage(side, th, s)
            if k == 1:  # the first ribs ring the narrow thoracic inlet
                widest = np.abs(shaft[:, 0]).max()
                shaft[:, 0] *= min(1.0, P.RIB1_HALF_WIDTH * self.a_max[side] / widest)
            s_head, s_tub = float(lv.s(l_head)), float(lv.s(l_head + P.TUBERCLE_BELOW_HEAD))
            x_angle = abs(shaft[0, 0])  # keep head and tubercle medial of the angle on small cages
            head = np.array([sign * min(P.RIB_HEAD_X * k_s, 0.4 * x_angle), s_head, float(self.z_vertebra(s_head))])
            z_tub = float(self.z_vertebra(s_tub)) - P.TUBERCLE_BEHIND_BODY * k_s
            tub = np.array([sign * min(P.TUBERCLE_X * k_s, 0.75 * x_angle), s_tub, z_tub])
            bones[k] = np.vstack([head, tub, shaft])
            curves[k] = (th, s)
        for k in range(1, 11):  # costal cartilages, in (|x|, S), from the end of the bony rib
            end = bones[k][-1]
            p0 = np.array([abs(end[0]), end[1]])
            if k <= 7:
                s_st = notch_s[k - 1]
                p2 = np.array([float(self.sternal_half_width(s_st)), s_st])
            else:
                p2 = _bezier(*beziers[k - 1], np.array([P.CARTILAGE_JOIN_AT]))[0]
            rise = p2[1] - p0[1]
            p1 = 0.5 * (p0 + p2) - np.array([0.0, P.CARTILAGE_SAG[k - 1] * abs(rise)])
            beziers[k] = (p0, p1, p2)
        return bones, curves, beziers

    def cartilage_points(self, side: str, bez: _Bezier, u: np.ndarray) -> np.ndarray:
        xs = _bezier(*bez, u)
        th = self.theta_of_x(side, xs[:, 0], xs[:, 1])
        return self.cage(side, th, xs[:, 1])

    def anterior_curve(
        self,
        side: str,
        k: int,
        curves: dict[int, tuple[np.ndarray, np.ndarray]],
        beziers: dict[int, _Bezier],
    ) -> tuple[np.ndarray, np.ndarray]:
        """(θ, S) samples of rib k from its angle to its anterior end (cartilage included)."""
        th, s = curves[k]
        if k in beziers:
            xs = _bezier(*beziers[k], np.linspace(0.0, 1.0, 16)[1:])
            th = np.concatenate([th, self.theta_of_x(side, xs[:, 0], xs[:, 1])])
            s = np.concatenate([s, xs[:, 1]])
        return th, s

    @staticmethod
    def crossing(th: np.ndarray, s: np.ndarray, line_theta: Callable[[np.ndarray], np.ndarray]) -> float | None:
        """S where a rib's (θ, S) curve first crosses a line θ_L(S), or None."""
        f = th - line_theta(s)
        idx = np.flatnonzero((f[:-1] > 0) & (f[1:] <= 0))
        if not len(idx):
            return None
        i = idx[0]
        w = f[i] / (f[i] - f[i + 1])
        return float(s[i] + w * (s[i + 1] - s[i]))

    def line_theta(self, side: str, line: str, x_mcl: float) -> Callable[[np.ndarray], np.ndarray]:
        if line in P.AXILLARY_THETA:
            th = P.AXILLARY_THETA[line]
            return lambda s: np.full(np.shape(s), th)
        if line == "sternal_border":
            return lambda s: self.theta_of_x(side, self.sternal_half_width(s), s)
        if line == "parasternal":  # midway between the lateral sternal and midclavicular lines (Gray's)
            return lambda s: self.theta_of_x(side, 0.5 * (self.sternal_half_width(s) + x_mcl), s)
        if line == "midclavicular":
            return lambda s: self.theta_of_x(side, np.full(np.shape(s), x_mcl), s)
        if line == "pmi":
            return lambda s: self.theta_of_x(side, np.full(np.shape(s), P.PMI_X_PER_MCL * x_mcl), s)
        raise AssertionError(line)

    # --- clavicle -------------------------------------------------------------------------------

    def clavicle(self, side: str) -> np.ndarray:
        sign = 1.0 if side == "left" else -1.0
        jn = self.st["jugular_notch"]
        # Sternoclavicular joint: at the clavicular notch, the manubrium's superolateral angle beside the notch.
        sc = np.array([sign * 0.8 * self.w_man, jn[1] - 0.004 * self.scale, jn[2] - 0.005 * self.scale])
        sh = self.f.to_axis(self.f.J[f"{side}_shoulder"])
        ac = sh + self.scale * np.array([-sign * P.ACROMION_MEDIAL_OF_SHOULDER, P.ACROMION_ABOVE_SHOULDER, 0.0])
        u = np.linspace(0.0, 1.0, 17)
        pts = sc + u[:, None] * (ac - sc)
        bow = np.where(u <= 2 / 3, np.sin(1.5 * np.pi * u), -0.5 * np.sin(3 * np.pi * (u - 2 / 3)))
        pts[:, 2] += P.CLAVICLE_BOW * self.scale * bow
        return pts

    # --- everything -----------------------------------------------------------------------------

    def build(self) -> ThoracicSkeleton:
        f, lv, st = self.f, self.lv, self.st
        L: dict[str, np.ndarray] = {}  # landmarks, axis coordinates
        N: dict[str, np.ndarray] = {n: np.array([0.0, 0.0, 1.0]) for n in st}  # outward thoracic normals
        lines: dict[str, np.ndarray] = {}
        clamp_lines: list[str] = []
        clamp_lms: list[str] = []
        L.update(st)

        # Spine: vertebral-body centres T1..T12.
        s_t = lv.s(np.arange(1, 13, dtype=float))
        spine = np.stack([np.zeros(12), s_t, self.z_vertebra(s_t)], axis=1)
        for k in range(12):
            L[f"t{k + 1}"] = spine[k]
        lines["spine"] = spine

        # Sternum centreline and outline.
        m, b, x = self.m["m"], self.m["b"], self.m["x"]
        sz = self.along(np.linspace(0.0, m + b + x, 25))
        sternum = np.stack([np.zeros(len(sz)), sz[:, 0], sz[:, 1]], axis=1)
        lines["sternum"] = sternum
        hw = self.sternal_half_width(sternum[:, 1])
        left = sternum + np.outer(hw, [1.0, 0.0, 0.0])
        right = sternum - np.outer(hw, [1.0, 0.0, 0.0])
        lines["sternum_outline"] = np.vstack([left, right[::-1], left[:1]])

        s_sa = st["sternal_angle"][1]
        L["thorax_centre"] = np.array([0.0, s_sa, self.zc])
        # The cage's long axis (its cross-sections are perpendicular to it), for display and for guidance.
        lines["thoracic_axis"] = np.array([[0.0, s_t[0], self.zc], [0.0, s_t[-1], self.zc]])
        x_mcl: dict[str, float] = {}
        for side in SIDES:
            clav = self.clavicles[side]
            lines[f"clavicle_{side}"] = clav
            clamp_lines.append(f"clavicle_{side}")
            L[f"{side}_sternoclavicular"], L[f"{side}_acromion"] = clav[0], clav[-1]
            L[f"{side}_shoulder"] = f.to_axis(f.J[f"{side}_shoulder"])
            x_mcl[side] = self.x_mcl[side]

            bones, curves, beziers = self.ribs(side)
            for k, pts in bones.items():
                lines[f"rib_{side}_{k}"] = pts
                clamp_lines.append(f"rib_{side}_{k}")
            u = np.linspace(0.0, 1.0, 12)
            for k, bez in beziers.items():
                lines[f"cartilage_{side}_{k}"] = self.cartilage_points(side, bez, u)
                clamp_lines.append(f"cartilage_{side}_{k}")
            j = P.CARTILAGE_JOIN_AT
            margin = [self.cartilage_points(side, beziers[7], np.linspace(1.0, j, 8))]
            for k in (8, 9):
                margin.append(self.cartilage_points(side, beziers[k], np.linspace(1.0, j, 8))[1:])
            margin.append(self.cartilage_points(side, beziers[10], np.linspace(1.0, 0.0, 8))[1:])
            margin_pts = np.vstack(margin)
            lines[f"costal_margin_{side}"] = margin_pts
            clamp_lines.append(f"costal_margin_{side}")
            L[f"{side}_costal_margin_lowest"] = margin_pts[np.argmin(margin_pts[:, 1])]
            clamp_lms.append(f"{side}_costal_margin_lowest")

            # Rib crossings of each vertical line, then intercostal points midway between ribs.
            ant = {k: self.anterior_curve(side, k, curves, beziers) for k in range(1, 11)}
            for line in (*LINES, "pmi"):
                lt = self.line_theta(side, line, x_mcl[side])
                cross = {k: self.crossing(*ant[k], lt) for k in range(1, 11)}
                spaces = ICS_SPACES if line != "pmi" else ((5,) if side == "left" else ())
                for sp in spaces:
                    s_up, s_dn = cross.get(sp), cross.get(sp + 1)
                    if s_up is None:
                        raise AnatomyError(f"rib {sp} does not cross the {side} {line} line; the cage is degenerate")
                    if s_dn is None:  # the next rib ends before this line (costal margin): one spacing below
                        prev = cross.get(sp - 1)
                        s_dn = s_up - (prev - s_up if prev is not None else 0.02 * self.scale)
                    s_ics = 0.5 * (s_up + s_dn)
                    name = "pmi" if line == "pmi" else ics_name(sp, side, line)
                    th = float(lt(np.array([s_ics]))[0])
                    L[name] = self.cage(side, th, np.array([s_ics]))[0]
                    N[name] = self.cage_normal(side, th, s_ics)
                    clamp_lms.append(name)
                if line in P.LUNG_BORDER_RIB:
                    rib = P.LUNG_BORDER_RIB[line]
                    s_b = cross.get(rib)
                    if s_b is not None:
                        nm = f"lung_border_{side}_{line}"
                        th = float(lt(np.array([s_b]))[0])
                        L[nm] = self.cage(side, th, np.array([s_b]))[0]
                        N[nm] = self.cage_normal(side, th, s_b)
                        clamp_lms.append(nm)
                # Surface reference line: the cage line projected radially to the skin.
                if line != "pmi":
                    lo = 3.0 if line in P.AXILLARY_THETA else 2.5
                    ss = lv.s(np.linspace(lo, 12.0, 16))
                    lines[f"{side}_{line}"] = self._to_skin(self.cage(side, lt(ss), ss))
            L[f"{side}_axilla"] = L[ics_name(2, side, "midaxillary")].copy()
            N[f"{side}_axilla"] = N[ics_name(2, side, "midaxillary")].copy()
        lines["midline"] = self._to_skin(
            self.cage("left", np.zeros(16), np.linspace(st["jugular_notch"][1], st["subxiphoid"][1], 16))
        )

        # Keep the cage inside the skin, whatever the body shape (breasts, thin chests).
        for name in clamp_lines:
            lines[name] = self.clamp_inside(lines[name])
        if clamp_lms:
            pts = self.clamp_inside(np.stack([L[n] for n in clamp_lms]))
            for n, p in zip(clamp_lms, pts, strict=True):
                L[n] = p

        L = {k: f.to_w(v) for k, v in L.items()}
        N = {k: normalize(v @ f.R.T) for k, v in N.items()}
        lines_w = {k: f.to_w(v) for k, v in lines.items() if len(v) >= 2}
        T = make_transform(f.Rt, L["sternal_angle"])
        meas = {
            "sternum_length": m + b + x,
            "manubrium_length": m,
            "sternal_body_length": b,
            "xiphoid_length": x,
            "scale": self.scale,
            "notch_to_hips": self.m["d_hips"],
            "gender": f.gender,
            "presternal_depth": f.t_sternum,
            "chest_depth": self.chest_depth,
            "midclavicular_left": x_mcl["left"],
            "midclavicular_right": x_mcl["right"],
            "cage_half_width_left": self.a_max["left"],
            "cage_half_width_right": self.a_max["right"],
        }
        return ThoracicSkeleton(
            landmarks=L, lines=lines_w, T_world_thorax=T, backend=ParametricThorax.name, measurements=meas, normals=N
        )

    def _to_skin(self, pts: np.ndarray) -> np.ndarray:
        """Project (N,3) axis-coordinate points radially (from the axis) onto the skin; misses are dropped."""
        c = np.stack([np.zeros(len(pts)), pts[:, 1], np.full(len(pts), self.zc)], axis=1)
        v = pts - c
        d = self.f.cast_axis(c, v)  # trunk only: a line drawn across an arm would mislead
        ok = np.isfinite(d)
        return c[ok] + normalize(v[ok]) * d[ok, None]
