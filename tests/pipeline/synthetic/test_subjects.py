import math

import numpy as np

from pipeline.synthetic.generate import preset
from pipeline.synthetic.subjects import HEIGHT_RANGE_M, sample_subject


def test_subjects_are_diverse_adults_and_reproducible():
    subjects = [sample_subject(seed) for seed in range(24)]
    heights = np.array([s.height_m for s in subjects])
    bmis = np.array([s.bmi for s in subjects])
    assert {s.sex for s in subjects} == {"male", "female"}
    assert HEIGHT_RANGE_M == (1.50, 1.95)
    assert heights.min() >= 1.50 - 0.01 and heights.max() <= 1.95 + 0.01
    assert bmis.min() < 20 and bmis.max() > 27, "a wide weight range, lean to overweight"
    assert all(s.local_changes and 0.002 <= s.tissue_amplitude <= 0.006 for s in subjects)
    assert sample_subject(5) == sample_subject(5)


def test_default_capture_is_headset_like():
    config = preset("default")
    assert (config.rgb.width, config.rgb.height) == (640, 480) and 60 <= config.rgb.hfov_deg <= 70
    f = config.rgb.K[0, 0]
    assert math.isclose(2 * math.degrees(math.atan(config.rgb.width / 2 / f)), config.rgb.hfov_deg)
    assert config.trajectory.n_views == 8 and config.trajectory.eye_height == (1.5, 1.8)
    assert 50_000 <= config.depth.max_points <= 150_000
