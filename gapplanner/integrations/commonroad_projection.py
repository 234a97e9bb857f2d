"""A fast projection onto a route's reference path, for the perception of every planning cycle.

``ReferencePath.project`` (a global k-d tree search, then Newton's method on the spline) has a
fixed cost of about half a millisecond per call, a third of a planning cycle. The route's
path is smooth and gently curved (curvature below 1e-3 1/m on the exiD routes), so a table of
its points, unit tangents and curvatures every :data:`TABLE_STEP` metres answers the same
question to well under a millimetre: the nearest knot ``k`` (k-d tree), then the local circle
through it. With ``u = p - r_k`` split along the knot's tangent ``t_k`` and normal ``n_k``
(``a = u . t_k``, ``b = u . n_k``),

    s = s_k + atan2(kappa_k a, 1 - kappa_k b) / kappa_k             (s_k + a when kappa_k = 0)
    d = (1 - sqrt((1 - kappa_k b)^2 + (kappa_k a)^2)) / kappa_k     (b when kappa_k = 0)

the arc length and offset of ``p`` on the osculating circle at ``s_k``; with ``|s - s_k| <=``
``TABLE_STEP / 2`` the error is of order ``kappa' (s - s_k)^2 |d|``. Beyond the path's ends the
path continues along its end tangent (as ``ReferencePath``): there ``kappa`` is taken as 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from gapplanner.reference_path import ReferencePath

FloatArray = NDArray[np.float64]

TABLE_STEP = 0.5
"""Spacing of the table's knots along the path [m]."""


@dataclass(frozen=True, slots=True, eq=False)
class RouteProjection:
    """Tabulated ``reference`` (knots every :data:`TABLE_STEP` m) and its fast projection."""

    reference: ReferencePath
    s: FloatArray
    """Knot arc lengths, shape (K,) [m]."""
    point: FloatArray
    """Knot positions, shape (K, 2) [m]."""
    tangent: FloatArray
    """Unit tangents, shape (K, 2)."""
    heading: FloatArray
    """Tangent angles, shape (K,) [rad]."""
    kappa: FloatArray
    """Curvature, shape (K,) [1/m] (0 at the two end knots: the path goes on straight)."""
    tree: cKDTree

    @classmethod
    def of(cls, reference: ReferencePath) -> RouteProjection:
        """The table of ``reference`` (a path of finite length)."""
        n = max(2, int(np.ceil(reference.length / TABLE_STEP)) + 1)
        s = np.linspace(0.0, reference.length, n)
        points = reference.points(s)
        kappa = np.array(points.curvature, dtype=np.float64)
        kappa[[0, -1]] = 0.0
        return cls(
            reference=reference,
            s=s,
            point=np.asarray(points.position, dtype=np.float64),
            tangent=np.asarray(points.tangent, dtype=np.float64),
            heading=np.asarray(points.heading, dtype=np.float64),
            kappa=kappa,
            tree=cKDTree(points.position),
        )

    def project(self, xy: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(s, d, heading)`` of the points ``xy`` (n, 2) [m]: arc length [m], offset to the left
        [m] and the path's heading there [rad], each (n,)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        _, k = self.tree.query(p)
        u = p - self.point[k]
        t = self.tangent[k]
        a = u[:, 0] * t[:, 0] + u[:, 1] * t[:, 1]
        b = u[:, 1] * t[:, 0] - u[:, 0] * t[:, 1]
        kappa = self.kappa[k]
        beyond = ((k == 0) & (a < 0.0)) | ((k == self.s.size - 1) & (a > 0.0))
        kappa = np.where(beyond, 0.0, kappa)
        bent = np.abs(kappa) > 1e-12
        safe = np.where(bent, kappa, 1.0)
        one = 1.0 - kappa * b
        ds = np.where(bent, np.arctan2(kappa * a, one) / safe, a)
        d = np.where(bent, (1.0 - np.hypot(one, kappa * a)) / safe, b)
        return self.s[k] + ds, d, self.heading[k] + kappa * ds
