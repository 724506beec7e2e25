"""Plain JSON values from the pipeline's numbers: NaN and infinities become null.

JSON has no NaN or infinity (Python's ``json`` writes them as bare ``NaN``, which
browsers and strict parsers refuse), while the pipeline uses NaN for "not measured".
Every file and report the pipeline writes goes through :func:`json_safe` and is then
dumped with ``allow_nan=False``, so a stray non-finite number is null, not a broken file.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np


def json_safe(value: Any) -> Any:
    """A JSON-ready copy of ``value``: non-finite floats become None; numpy scalars and arrays,
    tuples and mappings become plain floats, ints, bools, lists and dicts with string keys.

    Anything else (str, None, Python ints and bools) is returned as it is.
    """
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value
