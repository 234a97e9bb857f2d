"""Stage 5 of a planning cycle: the per-gap records (:class:`~gapplanner.records.GapPlan`).

A reachable gap gets its best candidate's trajectory (the longitudinal states on knots 0..N
and its lateral profile), cost terms, min ttc/thw and manoeuvre; an unreachable one the reason
of the largest verdict code among its candidates ("blocked" for an ego-lane gap other than the
own gap, "lateral" when no lateral profile gave it a candidate).
"""

from __future__ import annotations

import numpy as np

from gapplanner import _kernels as kernels
from gapplanner import _kernels_decide as decide_kernels
from gapplanner._numerics import IntArray
from gapplanner.candidates import Cycle
from gapplanner.checks import REASONS
from gapplanner.records import CostTerms, FloatArray, GapPlan, Trajectory


def gap_plans(
    cyc: Cycle,
    t: FloatArray,
    rows: IntArray,
    best: IntArray,
    verdict: IntArray,
    sva: FloatArray,
    aux: FloatArray,
) -> tuple[GapPlan, ...]:
    """One :class:`GapPlan` per gap of ``cyc`` (``G`` gaps, ``C`` candidates of which ``L`` were
    decided beyond the pre-checks, knot times ``t`` (N+1,) [s]).

    Args:
        rows: (L,) the candidate of each row of the per-row arrays below.
        best: (G,) each gap's best row, -1 where none passed.
        verdict: (C,) verdict code of each candidate (:mod:`gapplanner.checks`).
        sva: (L, 4N) [jerks [m/s^3] | s | v | a at knots 1..N] of each row.
        aux: (AUX_ROWS, L) per-row numbers: the weighted (jerk, speed, gap fit) terms and min
            ttc / thw [s] (rows ``AUX_*`` of :mod:`gapplanner._kernels`).
    """
    pr = cyc.problems
    x0 = pr.x0
    n_gaps = len(cyc.gaps)
    summary = decide_kernels.gap_summary(verdict, pr.gap_index, n_gaps)
    plans: list[GapPlan] = []
    lat = cyc.profiles
    inf = np.inf
    for gap, r, blocked, has_cand, code in zip(
        cyc.gaps, best.tolist(), cyc.blocked.tolist(), summary[1].tolist(), summary[0].tolist(), strict=True
    ):
        if r < 0:
            if blocked:
                reason = "blocked"
            elif not has_cand:
                reason = "lateral"
            else:
                reason = REASONS[code] or "infeasible"
            plans.append(GapPlan(gap, False, None, None, inf, inf, None, reason, None))
            continue
        i = int(pr.profile_index[rows[r]])
        knots = decide_kernels.trajectory_rows(x0, sva, r)  # (s, speed, accel, jerk) on knots 0..N
        traj = Trajectory(
            t=t,
            s=knots[0],
            d=lat.d[i],
            speed=knots[1],
            accel=knots[2],
            jerk=knots[3, :-1],
            lat_speed=lat.lat_speed[i],
            lat_accel=lat.lat_accel[i],
            lat_jerk=lat.lat_jerk[i],
        )
        cost = CostTerms(
            lon_jerk=float(aux[kernels.AUX_JERK, r]),
            lat_jerk=float(lat.cost_jerk[i]),
            speed=float(aux[kernels.AUX_SPEED, r]),
            lane_center=float(lat.cost_lane[i]),
            gap_fit=float(aux[kernels.AUX_FIT, r]),
        )
        plans.append(
            GapPlan(
                gap=gap,
                reachable=True,
                trajectory=traj,
                cost=cost,
                min_ttc=float(aux[kernels.AUX_TTC, r]),
                min_thw=float(aux[kernels.AUX_THW, r]),
                lane_change_duration=lat.duration[i],
                lane_change_delay=lat.delay[i],
            )
        )
    return tuple(plans)
