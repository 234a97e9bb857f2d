"""Stage 5 of a planning cycle: the per-gap records (:class:`~gapplanner.records.GapPlan`).

A reachable gap gets its best candidate's trajectory (the longitudinal states on knots 0..N
and its lateral profile), cost terms, min ttc/thw and manoeuvre; an unreachable one the reason
of the largest verdict code among its candidates ("blocked" for an ego-lane gap other than the
own gap, "lateral" when no lateral profile gave it a candidate).
"""

from __future__ import annotations

import numpy as np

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
    lon_terms: FloatArray,
    ttc_all: FloatArray,
    thw_all: FloatArray,
    U: FloatArray,
    s: FloatArray,
    v: FloatArray,
    a: FloatArray,
) -> tuple[GapPlan, ...]:
    """One :class:`GapPlan` per gap of ``cyc`` (``G`` gaps, ``C`` candidates of which ``L`` were
    decided beyond the pre-checks, knot times ``t`` (N+1,) [s]).

    Args:
        rows: (L,) the candidate of each row of the per-row arrays below.
        best: (G,) each gap's best row, -1 where none passed.
        verdict: (C,) verdict code of each candidate (:mod:`gapplanner.checks`).
        lon_terms: (3, L) weighted longitudinal cost terms (jerk, speed, gap fit).
        ttc_all, thw_all: (L,) min ttc / thw [s].
        U: (L, N) jerks [m/s^3]; ``s``, ``v``, ``a``: (L, N) states at knots 1..N.
    """
    pr = cyc.problems
    x0 = pr.x0
    n_gaps = len(cyc.gaps)
    if n_gaps == 1:  # plan_gap: every candidate belongs to the one gap
        gap_reason = np.array([int(verdict.max()) if verdict.size else 0], dtype=np.int64)
    else:
        gap_reason = np.zeros(n_gaps, dtype=np.int64)
        np.maximum.at(gap_reason, pr.gap_index, verdict)
    has = np.zeros(n_gaps, dtype=np.bool_)
    has[pr.gap_index] = True
    has_candidate = has.tolist()
    plans: list[GapPlan] = []
    lat = cyc.profiles
    n1 = t.shape[0]
    inf = np.inf
    for gap, r, blocked, has_cand, code in zip(
        cyc.gaps, best.tolist(), cyc.blocked.tolist(), has_candidate, gap_reason.tolist(), strict=True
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
        sva = np.empty((3, n1))  # (s, speed, accel) at knots 0..N, one buffer
        sva[:, 0] = x0
        sva[0, 1:] = s[r]
        sva[1, 1:] = v[r]
        sva[2, 1:] = a[r]
        traj = Trajectory(
            t=t,
            s=sva[0],
            d=lat.d[i],
            speed=sva[1],
            accel=sva[2],
            jerk=U[r].copy(),
            lat_speed=lat.lat_speed[i],
            lat_accel=lat.lat_accel[i],
            lat_jerk=lat.lat_jerk[i],
        )
        cost = CostTerms(
            lon_jerk=float(lon_terms[0, r]),
            lat_jerk=float(lat.cost_jerk[i]),
            speed=float(lon_terms[1, r]),
            lane_center=float(lat.cost_lane[i]),
            gap_fit=float(lon_terms[2, r]),
        )
        plans.append(
            GapPlan(
                gap=gap,
                reachable=True,
                trajectory=traj,
                cost=cost,
                min_ttc=float(ttc_all[r]),
                min_thw=float(thw_all[r]),
                lane_change_duration=lat.duration[i],
                lane_change_delay=lat.delay[i],
            )
        )
    return tuple(plans)
