"""Synthetic adult patients sampled from Anny (SIMULATION).

A subject is Anny's phenotype (sex, age, muscle, weight, height, proportions),
plus local shape changes and a smooth soft-tissue/clothing offset that the
registration never fits, so that fitting is never the exact inverse of
generation. Standing height is drawn from sex-specific adult distributions
(clipped to 1.50–1.95 m) and reached by solving for Anny's height coefficient.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from pipeline.body import AnnyBody, shared_anny

#: Anny local shape changes the simulator applies and the registration never fits.
SYNTHETIC_LOCAL_CHANGES: tuple[str, ...] = (
    "torso-scale-depth-incr",
    "torso-scale-horiz-incr",
    "torso-scale-vert-incr",
    "torso-vshape-incr",
    "torso-muscle-pectoral-incr",
    "stomach-pregnant-incr",
    "breast-volume-vert-up",
    "breast-dist-incr",
    "hip-scale-horiz-incr",
    "hip-scale-depth-incr",
    "buttocks-volume-incr",
    "measure-shoulder-dist-incr",
    "neck-scale-horiz-incr",
    "l-upperarm-fat-incr",
    "r-upperarm-fat-incr",
    "l-upperleg-fat-incr",
    "r-upperleg-fat-incr",
)

HEIGHT_RANGE_M = (1.50, 1.95)
# Adult stature, mean and SD in metres (NCD-RisC 2016, high-income countries, rounded).
_STATURE = {"male": (1.76, 0.07), "female": (1.63, 0.065)}
# Skin tones (sRGB), light to dark.
SKIN_TONES: tuple[tuple[int, int, int], ...] = (
    (241, 204, 178),
    (224, 180, 148),
    (198, 145, 108),
    (161, 110, 77),
    (112, 72, 48),
)


@dataclass(frozen=True)
class Subject:
    """One synthetic patient.

    Attributes:
        seed: The seed it was drawn from.
        sex: ``"male"`` or ``"female"``.
        phenotype: Anny phenotype coefficients by name, each in [0, 1].
        local_changes: Anny local change coefficients (see SYNTHETIC_LOCAL_CHANGES).
        tissue_amplitude: Amplitude in metres of the smooth soft-tissue/clothing offset.
        tissue_waves: (K,4) wave vectors (rad/m, in B rest coordinates) and phases of the offset.
        skin_tone: sRGB skin colour.
        height_m: Standing height of the rest mesh.
        mass_kg: Mass estimated from the mesh volume (density 980 kg/m³).
    """

    seed: int
    sex: str
    phenotype: dict[str, float]
    local_changes: dict[str, float]
    tissue_amplitude: float
    tissue_waves: tuple[tuple[float, float, float, float], ...]
    skin_tone: tuple[int, int, int]
    height_m: float
    mass_kg: float

    @property
    def bmi(self) -> float:
        return self.mass_kg / self.height_m**2

    def to_json(self) -> dict:
        d = asdict(self)
        d["bmi"] = self.bmi
        return d

    def shape_tensor(self, body: AnnyBody) -> torch.Tensor:
        """(1,S) phenotype coefficients in ``body.shape_names`` order."""
        return torch.tensor([[self.phenotype[n] for n in body.shape_names]], dtype=body.dtype)

    def local_tensor(self, body: AnnyBody) -> torch.Tensor:
        """(1,L) local change coefficients in ``body.local_shape_names`` order (0 for the others)."""
        return torch.tensor([[self.local_changes.get(n, 0.0) for n in body.local_shape_names]], dtype=body.dtype)

    def tissue_offset(self, rest_points: np.ndarray) -> np.ndarray:
        """(V,) smooth offset in metres along the surface normal at (V,3) rest-pose B coordinates."""
        w = np.asarray(self.tissue_waves)
        phase = rest_points @ w[:, :3].T + w[:, 3]
        return self.tissue_amplitude * np.sin(phase).mean(axis=1) * np.sqrt(2.0)


def synthetic_body() -> AnnyBody:
    """The Anny instance the simulator poses (with the synthetic local changes)."""
    return shared_anny(SYNTHETIC_LOCAL_CHANGES)


def _rest_heights(body: AnnyBody, shape: torch.Tensor, local: torch.Tensor) -> np.ndarray:
    params = body.default_params(batch_size=shape.shape[0])
    params.shape, params.local_shape = shape, local.expand(shape.shape[0], -1)
    with torch.no_grad():
        z = body(params).vertices[..., 2]
    return (z.amax(1) - z.amin(1)).double().numpy()


def sample_subject(seed: int) -> Subject:
    """Draw a reproducible adult patient from ``seed``."""
    rng = np.random.default_rng(seed)
    body = synthetic_body()
    sex = "male" if rng.random() < 0.5 else "female"
    phenotype = {
        "gender": float(rng.uniform(0.0, 0.1) if sex == "male" else rng.uniform(0.9, 1.0)),
        "age": float(rng.uniform(0.62, 0.95)),
        "muscle": float(rng.uniform(0.2, 0.8)),
        # Beyond Anny's [0, 1] anchors (extrapolated) for obese patients.
        "weight": float(rng.uniform(0.05, 1.4)),
        "height": 0.5,
        "proportions": float(rng.uniform(0.3, 0.7)),
    }
    local = {n: float(np.clip(rng.normal(0.0, 0.2), -0.4, 0.4)) for n in SYNTHETIC_LOCAL_CHANGES}
    mean, sd = _STATURE[sex]
    target = float(np.clip(rng.normal(mean, sd), *HEIGHT_RANGE_M))

    # Height is monotonic in Anny's height coefficient: evaluate a grid in one batch, interpolate.
    grid = np.linspace(0.0, 1.0, 11)
    base = torch.tensor([[phenotype[n] for n in body.shape_names]], dtype=body.dtype).repeat(len(grid), 1)
    base[:, body.shape_names.index("height")] = torch.as_tensor(grid, dtype=body.dtype)
    local_t = torch.tensor([[local.get(n, 0.0) for n in body.local_shape_names]], dtype=body.dtype)
    heights = _rest_heights(body, base, local_t)
    phenotype["height"] = float(np.interp(target, heights, grid))

    k = 6
    directions = rng.normal(size=(k, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    wavelengths = rng.uniform(0.15, 0.45, size=k)
    waves = np.column_stack([directions * (2 * np.pi / wavelengths)[:, None], rng.uniform(0, 2 * np.pi, k)])

    shape_t = torch.tensor([[phenotype[n] for n in body.shape_names]], dtype=body.dtype)
    params = body.default_params()
    params.shape, params.local_shape = shape_t, local_t
    rest = body.posed(params)
    # Mass from the enclosed volume at the density of the human body (~980 kg/m³), as Anny estimates it.
    mass = abs(float(rest.trimesh().volume)) * 980.0
    return Subject(
        seed=seed,
        sex=sex,
        phenotype=phenotype,
        local_changes=local,
        tissue_amplitude=float(rng.uniform(0.002, 0.006)),
        tissue_waves=tuple((float(kx), float(ky), float(kz), float(phase)) for kx, ky, kz, phase in waves),
        skin_tone=SKIN_TONES[int(rng.integers(len(SKIN_TONES)))],
        height_m=float(np.ptp(rest.vertices[:, 2])),
        mass_kg=mass,
    )
