"""Checks of what a worker receives, shared by the estimators' descriptions."""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np


def finite(value: Any) -> bool:
    """A JSON number that is a finite float (JSON allows integers no float can hold)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def number(data: dict[str, Any], name: str) -> float:
    value = data.get(name)
    if value is None or not finite(value):
        raise ValueError(f"{name} is not a finite number: {value!r}")
    return float(value)


def layer_count(arrays: dict[str, np.ndarray]) -> int:
    """How many ``w0, w1, ...`` layers the arrays hold."""
    return sum(1 for k in arrays if re.fullmatch(r"w\d+", k))


def integer(data: dict[str, Any], name: str, low: int, high: int) -> int:
    """A JSON integer in ``[low, high]`` (a float or a bool is refused)."""
    value = data.get(name)
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{name} is not an integer in [{low}, {high}]: {value!r}")
    return value
