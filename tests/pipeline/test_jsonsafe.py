"""NaN → null for the pipeline's JSON files (pipeline.jsonsafe)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pipeline.jsonsafe import json_safe


@pytest.mark.parametrize("x", [math.nan, math.inf, -math.inf, np.float32("nan"), np.float64("inf")])
def test_non_finite_numbers_become_null(x):
    assert json_safe(x) is None


def test_nested_values_become_plain_strict_json():
    value = {
        "icp": {"rms_m": np.float32(0.25), "steps": (np.int64(3), 4), "failed": np.bool_(False)},
        "residuals": np.array([1.0, np.nan]),
        "warnings": [],
        "note": None,
        7: "a non-string key",
    }
    out = json_safe(value)
    assert out == {
        "icp": {"rms_m": 0.25, "steps": [3, 4], "failed": False},
        "residuals": [1.0, None],
        "warnings": [],
        "note": None,
        "7": "a non-string key",
    }
    assert type(out["icp"]["rms_m"]) is float and type(out["icp"]["steps"][0]) is int
    assert json.loads(json.dumps(out, allow_nan=False)) == out  # strict JSON: no NaN token


def test_finite_values_are_unchanged():
    value = {"a": [0.1, -2.5e-300, 1e300], "b": "NaN", "c": True, "d": 3}
    assert json_safe(value) == value
