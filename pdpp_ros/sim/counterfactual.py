"""Counterfactual ego goals: other goals the ego could have had at a sample's current step.

For a sample cut while the ego drives on a lane, :func:`alternative_goals` picks free spots
near it (and the exit) with feasible paths from its pose, preferring those whose paths leave
the factual one within the sample's horizon; the branches are simulated in
:mod:`pdpp_ros.sim.samples`.
"""

from __future__ import annotations

import numpy as np

from pdpp_ros.sim.motion import Path
from pdpp_ros.sim.planner import Planner
from pdpp_ros.sim.routing import LanePosition
from pdpp_ros.sim.traffic import Episode, SimConfig


def divergence(factual: Path, s0: float, other: Path, reach: float) -> float:
    """Arc length after which ``other`` (from its start) leaves ``factual`` (from ``s0``) by > 0.75 m."""
    d = np.arange(0.0, reach, 1.0)
    fx = np.interp(s0 + d, factual.s, factual.xy[:, 0])
    fy = np.interp(s0 + d, factual.s, factual.xy[:, 1])
    ox = np.interp(d, other.s, other.xy[:, 0])
    oy = np.interp(d, other.s, other.xy[:, 1])
    apart = np.flatnonzero(np.hypot(fx - ox, fy - oy) > 0.75)
    return float(d[apart[0]]) if len(apart) else np.inf


def alternative_goals(
    ep: Episode,
    factual: Path,
    s0: float,
    lane: LanePosition,
    ego_xy: np.ndarray,
    k: int,
    sim: SimConfig,
    rng: np.random.Generator,
    horizon_m: float = 20.0,
) -> list[tuple[np.ndarray, Path]]:
    """Up to ``k`` other ego goals (free spots near the ego, the exit) with paths from its pose,
    preferring goals whose paths leave the factual one within ``horizon_m`` (so the ego's future
    differs within the sample's horizon)."""
    lot = ep.lot
    planner = Planner(lot, sim.geometry)
    found: list[tuple[float, np.ndarray, Path]] = []
    if ep.ego_goal[0] != "exit":
        path = planner.to_exit(lane)
        if path is not None:
            found.append((divergence(factual, s0, path, horizon_m), lot.exit_point.copy(), path))
    free = np.flatnonzero(ep.free_spots)
    if len(free):
        heading = factual.heading[min(np.searchsorted(factual.s, s0), len(factual.s) - 1)]
        rel = lot.spot_center[free] - ego_xy
        ahead = rel @ heading
        dist = np.hypot(rel[:, 0], rel[:, 1])
        ok = (dist <= sim.cf_radius_m) & (ahead > 2.0)
        # Spots on the ego's aisle a few metres to one horizon ahead first: the ego turns off
        # towards them within the sample's future.
        same = lot.spot_aisle[free] == lane.aisle
        pref = (
            np.where(same & (ahead > 4.0) & (ahead < horizon_m + 6.0), 0.0, 1.0) + rng.random(len(free)) * 0.9
        )
        order = free[ok][np.argsort(pref[ok], kind="stable")][: 4 * k + 4]
        built = 0
        for spot in order:  # infeasible spots fail fast (no route); stop after a few real paths
            path = planner.to_spot(lane, int(spot), rng.random() < sim.reverse_park_share)
            if path is not None:
                found.append(
                    (divergence(factual, s0, path, horizon_m), lot.spot_center[int(spot)].copy(), path)
                )
                built += 1
                if built >= k + 1:
                    break
    # Goals that diverge within the horizon first (random among them), then the others.
    keys = [(0 if np.isfinite(div) else 1, rng.random()) for div, _, _ in found]
    chosen = [found[i] for i in sorted(range(len(found)), key=lambda i: keys[i])][:k]
    return [(goal, path) for _, goal, path in chosen]
