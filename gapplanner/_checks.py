"""What counts as a number at the public API, and the typed errors for everything else.

A *real* is an ``int``, a ``float`` or a numpy integer/floating scalar (``np.float32(25.0)``,
``np.int64(3)``); ``bool`` (and ``np.bool_``) and ``str`` never are, so ``True`` is not taken
for 1 and ``"40"`` not for 40.
"""

from __future__ import annotations

import math
from typing import TypeGuard

import numpy as np

from gapplanner.errors import PlannerInputError

_REAL_TYPES = (int, float, np.integer, np.floating)


def is_real(value: object) -> TypeGuard[int | float | np.integer | np.floating]:
    """``value`` is a real number (int, float or numpy real scalar), not a bool or str."""
    return isinstance(value, _REAL_TYPES) and not isinstance(value, bool)


def is_int(value: object) -> TypeGuard[int | np.integer]:
    """``value`` is an integer (int or numpy integer scalar), not a bool."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def plain(value: object) -> object:
    """A numpy scalar as the Python ``int``/``float`` it stands for; anything else unchanged."""
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def real(field: str, value: object, error: type[PlannerInputError] = PlannerInputError) -> float:
    """``value`` as a float; raises ``error`` naming ``field`` unless it is a finite real."""
    if not is_real(value):
        raise error(field, f"must be a finite number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise error(field, f"must be a finite number, got {value!r}")
    return x


def real_array(field: str, value: object) -> np.ndarray:
    """``value`` (a real or an array of reals) as a float64 array; raises naming ``field`` for
    strings, bools, objects and non-finite entries."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf":
        raise PlannerInputError(field, f"must be a number or an array of numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all():
        raise PlannerInputError(field, "must be finite")
    return arr
