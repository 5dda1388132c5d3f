"""JSON output: numpy values as plain numbers, inf and nan as null (JSON has neither)."""

from __future__ import annotations

import json
import math

import numpy as np


def finite_or_none(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite_or_none(v) for v in obj]
    return obj


def dumps(obj: object, **kw) -> str:
    return json.dumps(finite_or_none(obj), allow_nan=False, **kw)
