"""Argument checks shared by the controllers and wrappers: one rule, one message."""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np


def positive(name: str, value: Any, high: float | None = None, unit: str = "") -> float:
    """`value` as a float in (0, `high`] (no upper bound for None), or a ValueError that
    names it and the range (a string, a bool or NaN included)."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and bool(np.isfinite(value)) and value > 0
    if not ok or (high is not None and value > high):
        want = "a finite number > 0" if high is None else f"in (0, {high:g}]"
        raise ValueError(f"{name} must be {want}{f' ({unit})' if unit else ''}, got {value!r}")
    return float(value)
