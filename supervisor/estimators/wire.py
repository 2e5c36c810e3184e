"""Checks of what a worker receives, shared by the estimators' descriptions: numbers, and
the raw arrays of a network (``check_network``: Q^G's, the classifier's, the risk critic's)."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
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


STANDARDISED = frozenset({"mean", "std"})
"""The arrays beside the layers of a network that standardises its inputs."""


def standardised_size(arrays: dict[str, np.ndarray], who: str) -> int:
    """The input size of a network that standardises its inputs by ``mean`` and ``std``,
    once they are seen to fit."""
    shape = arrays["mean"].shape
    if len(shape) != 1 or shape[0] < 1 or arrays["std"].shape != shape:
        raise ValueError(f"{who}'s mean and std are not two vectors of one size")
    if not (arrays["std"] > 0).all():
        raise ValueError(f"{who}'s std is not positive")
    return int(shape[0])


def check_network(
    arrays: dict[str, np.ndarray],
    who: str,
    *,
    heads: bool,
    others: frozenset[str] = STANDARDISED,
    inputs: Callable[[dict[str, np.ndarray], str], int] | None = standardised_size,
    integers: frozenset[str] = frozenset(),
    what: str = "an MLP",
) -> int:
    """The raw arrays of ``who``'s network, as a worker received them, checked; its input
    size. ValueError names the array that does not fit.

    ``w0, b0, w1, ...`` chain from the inputs to one output, as ``[in, out]`` and ``[out]``
    per layer, or with ``heads``, as ``[heads, in, out]`` and ``[heads, 1, out]``; beside
    them only ``others``. Each array is finite floats (those in ``integers``: integers).
    ``inputs(arrays, who)`` checks the input statistics and gives the input size (by
    default ``mean`` and ``std``'s); None (with ``heads`` only): the size is ``w0``'s own,
    and the caller checks what feeds it."""
    layers = layer_count(arrays)
    expected = {f"{k}{i}" for k in "wb" for i in range(layers)} | others
    if layers == 0 or set(arrays) != expected:
        missing, extra = sorted(expected - set(arrays)), sorted(set(arrays) - expected)
        raise ValueError(f"{who}'s arrays are not {what}: missing {missing}, extra {extra}")
    for name, a in arrays.items():
        kind = "integers" if name in integers else "floats"
        if a.dtype.kind != kind[0] or not np.isfinite(a).all():
            raise ValueError(f"{who}'s array '{name}' is not finite {kind}")
    size = None if inputs is None else inputs(arrays, who)
    count = None
    if heads:
        w0 = arrays["w0"]
        # Without statistics to size it, w0 must have inputs and outputs of its own.
        if w0.ndim != 3 or min(w0.shape if size is None else w0.shape[:1]) < 1:
            raise ValueError(f"{who}'s w0 has shape {w0.shape}, not [heads, in, out]")
        count = w0.shape[0]
        if size is None:
            size = w0.shape[1]
    if size is None:
        raise TypeError("a network without heads is sized by its input statistics (inputs)")
    first = size
    shapes: tuple[tuple[int, ...], tuple[int, ...]]
    for i in range(layers):
        w, b = arrays[f"w{i}"], arrays[f"b{i}"]
        last = i == layers - 1
        if count is None:
            out = 1 if last else (w.shape[1] if w.ndim == 2 else -1)
            shapes = (size, out), (out,)
        else:
            out = 1 if last else (w.shape[2] if w.ndim == 3 else -1)
            shapes = (count, size, out), (count, 1, out)
        if (w.shape, b.shape) != shapes or out < 1:
            raise ValueError(f"{who}'s layer {i} has shapes {w.shape} and {b.shape}: no chain")
        size = out
    return int(first)
