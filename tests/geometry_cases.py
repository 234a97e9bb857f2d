"""Analytic reference curves the geometry tests share: circular arcs and clothoids as polylines."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.special import fresnel


def circle_arc(radius: float, angle: float, step_deg: float = 2.0) -> NDArray[np.float64]:
    """Polyline (n, 2) [m] of a left-turning arc of ``radius`` [m] over ``angle`` [rad] from (0, 0)
    heading +x, a point every ``step_deg`` degrees."""
    th = np.radians(np.arange(0.0, math.degrees(angle) + 1e-9, step_deg))
    return np.c_[radius * np.sin(th), radius * (1.0 - np.cos(th))]


def clothoid(rate: float, length: float, n: int = 200) -> NDArray[np.float64]:
    """Polyline (n, 2) [m] of the clothoid ``kappa(s) = rate * s`` (``rate`` [1/m^2]) over ``length``
    [m] from (0, 0) heading +x."""
    a = math.sqrt(math.pi / rate)
    fs, fc = fresnel(np.linspace(0.0, length, n) / a)
    return np.c_[a * fc, a * fs]
