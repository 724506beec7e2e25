"""Ground-truth bodies of the simulator (SIMULATION), for the anatomy and guidance tests.

Unlike :mod:`tests.pipeline.anatomy.bodies` (Anny's rest pose rigidly rotated onto the bed),
these are the posed, rolled, soft-tissue-offset bodies that
``pipeline.synthetic.generate.synthesize(preset("small", posture=..., seed=...))`` puts on the bed
(``case.scene.body``), with its own posture and phenotype: "the skeleton follows the posture"
does not hold by construction on them.

:func:`gt_body` builds that body with ``synthesize``'s own first step, without rendering the views or
simulating the depth frames (~0.8 s a body here, against ~5 s for ``synthesize``);
``test_simulator_bodies.py`` checks that it is the same body, and that
``case.ground_truth_guidance()`` gives the same skeleton and targets. Both builders are cached per
process, so the anatomy and the guidance tests share each body.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from pipeline.anatomy import ThoracicSkeleton, fit_thoracic_skeleton
from pipeline.body import PosedBody
from pipeline.guidance import ProbeTarget, place_probes

#: Synthesis seeds of the two subjects whose lateral ground-truth bodies the skeleton fit could not
#: use before d03a911 ("the fitted sternum does not run caudally from the jugular notch", in
#: left_lateral and right_lateral; supine fitted): subjects 2 and 4 of the default benchmark cohort
#: (``define_cohort(BenchConfig(seed=0))``), women of BMI 27.5 and 25.7 whose breasts fall to the
#: side and curve the midline skin tighter than the sternum's offset under it. No seed in 0..60
#: failed in either lateral posture.
REGRESSION_SEEDS: tuple[int, ...] = (1081530687, 1642588604)

#: (posture, seed) of the simulator bodies the tests use. Seed 3 is the supine body with the largest
#: A4C marker-to-left-axilla angle among seeds 0..24 (37.8°).
CASES: tuple[tuple[str, int], ...] = (
    ("supine", 0),
    ("supine", 3),
    *(("supine", s) for s in REGRESSION_SEEDS),
    ("left_lateral", 0),
    *(("left_lateral", s) for s in REGRESSION_SEEDS),
    ("right_lateral", 0),
    *(("right_lateral", s) for s in REGRESSION_SEEDS),
)


def case_id(case: tuple[str, int]) -> str:
    return f"{case[0]}-{case[1]}"


@dataclass(frozen=True, eq=False)
class SimBody:
    """A simulator ground-truth body and its guidance.

    Attributes:
        posture: The posture it was synthesised in.
        seed: ``SynthConfig.seed``.
        body: The ground-truth skin surface in W (``SyntheticCase.scene.body``).
        R_world_body: (3,3) its body frame B in W (columns: patient left, posterior, cranial),
            the posture's orientation including the simulator's random roll.
        skeleton: The fitted thoracic skeleton.
        targets: plane -> probe target, every plane (the ``"all"`` preset, as ``ground_truth_guidance``).
    """

    posture: str
    seed: int
    body: PosedBody
    R_world_body: np.ndarray
    skeleton: ThoracicSkeleton
    targets: dict[str, ProbeTarget]

    @property
    def left(self) -> np.ndarray:
        return self.R_world_body[:, 0]

    @property
    def posterior(self) -> np.ndarray:
        return self.R_world_body[:, 1]

    @property
    def cranial(self) -> np.ndarray:
        return self.R_world_body[:, 2]


@functools.cache
def gt_body(posture: str, seed: int) -> tuple[PosedBody, np.ndarray]:
    """The ground-truth body of ``synthesize(preset("small", posture=posture, seed=seed))`` and its
    (3,3) R_world_body, without rendering the views or simulating the depth frames."""
    from pipeline.synthetic.generate import preset, simulate_patient

    config = preset("small", posture=posture, seed=seed)
    _, scene = simulate_patient(config, np.random.default_rng(config.seed))
    return scene.body, scene.body_params.R_world_body()[0].double().numpy()


@functools.cache
def sim_body(posture: str, seed: int) -> SimBody:
    """The body of :func:`gt_body` with its skeleton and targets (fit failures propagate, uncached)."""
    body, R = gt_body(posture, seed)
    skeleton = fit_thoracic_skeleton(body)
    targets = {t.plane: t for t in place_probes(body, skeleton, posture, preset="all")}
    return SimBody(posture, seed, body, R, skeleton, targets)
