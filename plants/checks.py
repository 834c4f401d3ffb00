"""Input checks shared by every layer.

One helper, :func:`as_array`, checks the shape and finiteness of an array
argument; its errors name the argument, the expected shape and the actual one
(python-control style).  :class:`InputError` is the ValueError subclass that
every bad-input path in tiltup raises, so the CLI can turn it into one line on
stderr and exit code 2.
"""
from __future__ import annotations

import numpy as np


class InputError(ValueError):
    """Bad input: a file, a field or an argument with an unusable value."""


def as_array(value, name: str, shape: tuple | None = None, *, finite: bool = True) -> np.ndarray:
    """Return ``value`` as a float array, checking its shape.

    ``shape`` entries may be ``None`` (any size).  The error says, for example,
    ``Q: expected shape (6, 6), got (5, 5)``.
    """
    arr = np.asarray(value, dtype=float)
    if shape is not None:
        ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape))
        if not ok:
            want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
            raise InputError(f"{name}: expected shape {want}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: contains NaN or inf")
    return arr
