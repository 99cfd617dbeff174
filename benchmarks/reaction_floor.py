"""How much of the simulated reactions no predictor can know: a floor under ``RE_ratio``.

The what-if metrics (CONTRACT.md) score the predicted reaction of each non-ego agent against the
simulator's ``r_i = y_cf,i - y_fac,i``. The simulator is deterministic, but part of what decides a
reaction is not in anything a predictor sees at the sample's current time ``t0``: when a parked
car that has not moved yet will pull out (``AgentSpec.hold_until``), and when an agent that has
not entered yet will (``appear_at``). This script re-simulates cf_test-like samples (the same
generator, seed and episodes as ``pdpp-data sim``) with those two times jittered by up to
``± jitter`` seconds (only where they still lie after ``t0``, so the observed past is identical),
the factual branch and every alternative ego goal under the same draw, and asks how well any
single predicted reaction can do against all of them: per agent and goal, the best of the
resampled reactions (the medoid, by the metric's mean step distance) scored against each one.

    floor RE_ratio = sum over (draw, reacting agent) of |medoid - r_draw| / sum of |r_draw|

in CONTRACT.md's pooling (an agent reacts in a draw when max_t |r| > 0.5 m). It is a lower bound
on the unknowable part only for these two hidden times at this jitter: other hidden quantities
(where a moving agent is going, its top speed, the ego's own route beyond T_f) are left as they
are, so the true floor is higher. ``--jitter 0`` reproduces every draw and prints 0 (a check).

    .venv/bin/python benchmarks/reaction_floor.py --episodes 120 --jitter 1,3 --draws 6
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pdpp_ros.evaluate.whatif import agent_groups  # noqa: E402
from pdpp_ros.schema import AgentClass, DataConfig  # noqa: E402
from pdpp_ros.sim.counterfactual import divergence  # noqa: E402
from pdpp_ros.sim.planner import Planner  # noqa: E402
from pdpp_ros.sim.samples import _sample_jobs, agent_lane, run_episode  # noqa: E402
from pdpp_ros.sim.traffic import SimConfig  # noqa: E402
from pdpp_ros.sim.world import Recording  # noqa: E402

REACT_M = 0.5  # CONTRACT.md's react threshold
ROUTE_SPOTS = 6  # at most this many free spots (nearest ahead) as other destinations of a car
REVEAL_M = 4.0  # a route that leaves the car's path within this would have shown in its braking


def other_routes(run, job, sim) -> dict[int, list]:
    """Other destinations each cruising vehicle could have: {row: [paths from where it is]}.

    Vehicles present, moving faster than 1 m/s, not slowing (speed now >= 0.8 s ago - 0.3 m/s)
    and on a straight lane part; destinations: the exit and the nearest free spots ahead
    (the traffic's own choices), keeping only routes that stay on the car's path for
    ``REVEAL_M`` (else its braking would already show where it goes)."""
    world, rec, c = run.world, run.recording, job.step
    snap = run.snapshots[c]
    lot = run.episode.lot
    planner = Planner(lot, sim.geometry)
    speed = np.hypot(*rec.velocity[:, c].T)
    before = np.hypot(*rec.velocity[:, max(c - 2, 0)].T)
    free = np.flatnonzero(run.episode.free_spots)
    out: dict[int, list] = {}
    for row in range(1, world.num_agents):
        if not rec.mask[row, c] or world.is_ped[row] or world.cls[row] == int(AgentClass.CYCLIST):
            continue
        if speed[row] < 1.0 or speed[row] < before[row] - 0.3:
            continue
        lane = agent_lane(world, lot, row, float(snap.s[row]))
        if lane is None:
            continue
        here = rec.xy[row, c]
        heading = rec.velocity[row, c] / max(speed[row], 1e-6)
        rel = lot.spot_center[free] - here
        ahead = rel @ heading
        near = free[(ahead > 2.0) & (np.hypot(*rel.T) < 30.0)]
        near = near[np.argsort(np.hypot(*(lot.spot_center[near] - here).T))][:ROUTE_SPOTS]
        paths = [planner.to_exit(lane)] + [planner.to_spot(lane, int(sp), False) for sp in near]
        mine = world.paths[row]
        ok = [p for p in paths if p is not None and divergence(mine, float(snap.s[row]), p, 40.0) > REVEAL_M]
        if ok:
            out[row] = ok
    return out


def job_reactions(
    run, job, draws: int, jitter_s: float, rng: np.random.Generator, config: DataConfig, sim, routes=None
):
    """Reactions of every agent present at t0 under ``draws + 1`` draws of the hidden times (draw
    0 unchanged): returns (r (D, K, A, T, 2), known (D, K, A, T), considered agents (A,) bool,
    the ego's endpoint at T_f under each goal in draw 0 (K, 2)), or None when no goal moves the
    ego's endpoint by more than ``sim.cf_min_shift_m``."""
    world, tf = run.world, config.future_steps
    snap = run.snapshots[job.step]
    t0 = float(snap.t[0])
    n = world.num_agents
    paths = [world.paths[0]] + [path for _, path in job.alternatives]
    nb = len(paths)
    d = draws + 1
    w = world.batch([(snap, paths)] * d)
    for j in range(d):
        w.state.s[j * nb * n] = snap.s[0]  # the factual copy: the ego where it is on its own path
    later_hold = world.hold > t0 + 1e-6
    later_appear = snap.appear > t0 + 1e-6
    for j in range(1, d):
        shift_hold, shift_appear = rng.uniform(-jitter_s, jitter_s, (2, n))
        hold = np.where(later_hold, np.maximum(world.hold + shift_hold, t0), world.hold)
        appear = np.where(later_appear, np.maximum(snap.appear + shift_appear, t0 + 1e-3), snap.appear)
        rows = slice(j * nb * n, (j + 1) * nb * n)
        w.hold[rows] = np.tile(hold, nb)
        w.state.appear[rows] = np.tile(appear, nb)
        for row, options in (routes or {}).items():
            pick = int(rng.integers(len(options) + 1))  # 0: the route it really has
            if pick == 0:
                continue
            for b in range(nb):
                r = (j * nb + b) * n + row
                w.paths[r] = options[pick - 1]
                w.state.s[r] = 0.0  # the new path starts where the car is
    if routes:
        w._index_paths()
    rec = Recording.stack(w.run(tf * run.substeps, run.substeps)[1:])
    xy = rec.xy.reshape(d, nb, n, tf, 2)
    mask = rec.mask.reshape(d, nb, n, tf)
    recorded = run.recording
    c = job.step
    # Draw 0's factual copy is the recorded factual future (the re-simulation is exact).
    fac_rec, fac_mask = recorded.xy[:, c + 1 : c + tf + 1], recorded.mask[:, c + 1 : c + tf + 1]
    if not np.array_equal(mask[0, 0], fac_mask) or not np.allclose(
        np.where(fac_mask[..., None], xy[0, 0] - fac_rec, 0.0), 0.0, atol=1e-6
    ):
        raise RuntimeError(f"episode step {c}: the factual re-simulation departs from the recording")
    end = recorded.xy[0, c + tf]
    moves = np.hypot(*(xy[0, 1:, 0, -1] - end).T) > sim.cf_min_shift_m  # (K,) on draw 0
    if not moves.any():
        return None
    keep = 1 + np.flatnonzero(moves)
    r = xy[:, keep] - xy[:, :1]  # (D, K, N, T, 2)
    known = mask[:, keep] & mask[:, :1]
    here = recorded.mask[:, c].copy()
    here &= np.hypot(*(recorded.xy[:, c] - recorded.xy[0, c]).T) <= config.radius_m
    here[0] = False  # the ego's change is the intervention
    return r, known, here, xy[0, keep, 0, -1]


def floor_terms(r: np.ndarray, known: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per (draw, goal, agent): the medoid's error, |r| (both means over known steps) and reacting.

    r (D, K, A, T, 2), known (D, K, A, T). The medoid of an agent and goal is the draw whose
    reaction has the least summed error against all draws."""
    r = np.where(known[..., None], r, 0.0)
    count = np.maximum(known.sum(-1), 1)  # (D, K, A)
    # err[c, j] = mean over j's known steps of |r_c - r_j|
    diff = np.linalg.norm(r[:, None] - r[None], axis=-1)  # (C, J, K, A, T)
    err = np.where(known[None], diff, 0.0).sum(-1) / count[None]
    medoid = err.sum(1).argmin(0)  # (K, A)
    best = np.take_along_axis(err, medoid[None, None], 0)[0]  # (J, K, A)
    size = np.linalg.norm(r, axis=-1)
    r0 = np.where(known, size, 0.0).sum(-1) / count
    reacting = known.any(-1) & (np.where(known, size, 0.0).max(-1) > REACT_M)
    return best, r0, reacting


def clusters(ends: np.ndarray, radius_m: float) -> np.ndarray:
    """(K,) cluster label of each goal: single linkage of ego endpoints closer than ``radius_m``."""
    k = len(ends)
    label = np.arange(k)
    near = np.hypot(*(ends[:, None] - ends[None]).transpose(2, 0, 1)) < radius_m
    for _ in range(k):
        label = np.array([label[near[i]].min() for i in range(k)])
    return label


def token_terms(r: np.ndarray, known: np.ndarray, ends: np.ndarray, radius_m: float):
    """The floor of a predictor that sees only the ego's endpoint: goals whose endpoints lie within
    ``radius_m`` of each other (the same token) get one reaction, the medoid of theirs.
    r (1, K, A, T, 2), known (1, K, A, T) of one draw; returns best, r0, reacting (K, A) and
    whether each goal shares its cluster (K,)."""
    label = clusters(ends, radius_m)
    k, a = r.shape[1], r.shape[2]
    best, r0, reacting = np.zeros((k, a)), np.zeros((k, a)), np.zeros((k, a), bool)
    for lab in np.unique(label):
        idx = np.flatnonzero(label == lab)
        # the members of a cluster as the "draws" of floor_terms (one goal axis)
        b, z, rc = floor_terms(r[0, idx][:, None], known[0, idx][:, None])
        best[idx], r0[idx], reacting[idx] = b[:, 0], z[:, 0], rc[:, 0]
    shared = np.array([(label == label[i]).sum() > 1 for i in range(k)])
    return best, r0, reacting, shared


def sample_jobs(args, config: DataConfig, sim: SimConfig):
    """(episode, run, job) of every sample with alternative goals in ``args.episodes`` episodes of
    ``args.seed``, cut as ``pdpp-data sim`` cuts them."""
    for episode in range(args.episodes):
        run = run_episode(args.seed, episode, None, sim, config)
        if run is None:
            continue
        for job in _sample_jobs(run, args.seed, episode, args.counterfactuals, config, sim):
            if job.alternatives:
                yield episode, run, job


def pool(sums: dict[str, float], name: str, sel: np.ndarray, best: np.ndarray, r0: np.ndarray) -> None:
    """Add the selected (draw, goal, agent) terms to ``sums`` under ``name``."""
    sums[name + "|n"] += sel.sum()
    sums[name + "|err"] += best[sel].sum()
    sums[name + "|r0"] += r0[sel].sum()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=13, help="simulator seed (cf_test: 13)")
    p.add_argument("--episodes", type=int, default=120)
    p.add_argument("--draws", type=int, default=6, help="jittered draws beside the recorded one")
    p.add_argument("--jitter", default="1,3", help="comma-separated jitter half-widths in seconds")
    p.add_argument("--counterfactuals", type=int, default=3)
    p.add_argument("--rng-seed", type=int, default=0)
    p.add_argument(
        "--routes",
        action="store_true",
        help="also draw where each cruising vehicle goes (the exit or a free spot ahead, uniformly)",
    )
    p.add_argument(
        "--token-m",
        type=float,
        default=None,
        help="instead: the floor of an endpoint-conditioned predictor, goals whose ego endpoints at "
        "T_f lie within this many metres sharing one reaction (use with more --counterfactuals)",
    )
    args = p.parse_args(argv)
    if args.token_m is not None:
        return token_main(args)
    config, sim = DataConfig(), SimConfig()
    jitters = [float(x) for x in args.jitter.split(",")]
    sums = {j: defaultdict(float) for j in jitters}
    s_routes: dict[str, float] = defaultdict(float)
    start = time.perf_counter()
    jobs_done = 0
    for episode, run, job in sample_jobs(args, config, sim):
        routes = other_routes(run, job, sim) if args.routes else None
        if routes is not None:
            speed_now = np.hypot(*run.recording.velocity[:, job.step].T)
            vehicles = run.recording.mask[:, job.step] & ~run.world.is_ped & (speed_now > 1.0)
            vehicles[0] = False
            s_routes["vehicles"] += vehicles.sum()
            s_routes["drawn"] += len(routes)
            s_routes["options"] += sum(len(v) for v in routes.values())
        groups = agent_groups(run.world.cls[None], run.recording.velocity[None, :, job.step])[0]
        for jitter in jitters:
            rng = np.random.default_rng([args.rng_seed, episode, job.step, int(jitter * 1000)])
            out = job_reactions(run, job, args.draws, jitter, rng, config, sim, routes)
            if out is None:
                break
            r, known, here, _ = out
            best, r0, reacting = floor_terms(r[:, :, here], known[:, :, here])
            s = sums[jitter]
            for g in np.unique(groups[here]):
                pool(s, g, reacting & (groups[here] == g)[None, None], best, r0)
            pool(s, "all", reacting, best, r0)
            # reacting in the recorded draw but not in every draw (or the reverse)
            s["flip"] += (reacting.any(0) & ~reacting.all(0)).sum()
            s["react_any"] += reacting.any(0).sum()
        else:
            jobs_done += 1
    seconds = time.perf_counter() - start
    print(
        f"seed {args.seed}, {args.episodes} episodes, {jobs_done} samples with goals, "
        f"{args.draws} jittered draws each{', routes drawn too' if args.routes else ''}, {seconds:.0f} s"
    )
    if args.routes and s_routes["vehicles"]:
        print(
            f"routes: {s_routes['drawn'] / s_routes['vehicles']:.3f} of the vehicles moving faster than "
            f"1 m/s had other destinations drawn ({s_routes['options'] / max(s_routes['drawn'], 1):.1f} "
            "on average beside their own)"
        )
    for jitter in jitters:
        s = sums[jitter]
        ratio = s["all|err"] / s["all|r0"] if s["all|r0"] > 0 else float("nan")
        flip = s["flip"] / s["react_any"] if s["react_any"] else float("nan")
        print(
            f"\njitter ±{jitter:g} s: floor RE_ratio {ratio:.3f} over {int(s['all|n'])} reacting "
            f"(draw, agent, goal); agents reacting in some draws and not in others: {flip:.3f}"
        )
        names = sorted({k.split("|")[0] for k in s if "|" in k} - {"all"})
        total_r0 = s["all|r0"]
        for g in names:
            n, err, r0 = s[g + "|n"], s[g + "|err"], s[g + "|r0"]
            if n:
                share, floor = r0 / total_r0, err / r0
                print(f"  {g:18s} reacting {int(n):6d}  RE0 share {share:.3f}  floor RE_ratio {floor:.3f}")
    return 0


def token_main(args) -> int:
    config, sim = DataConfig(), SimConfig()
    s: dict[str, float] = defaultdict(float)
    start = time.perf_counter()
    done = 0
    for _, run, job in sample_jobs(args, config, sim):
        out = job_reactions(run, job, 0, 0.0, np.random.default_rng(0), config, sim)
        if out is None:
            continue
        r, known, here, ends = out
        best, r0, reacting, shared = token_terms(r[:, :, here], known[:, :, here], ends, args.token_m)
        done += 1
        s["goals"] += len(ends)
        s["goals_shared"] += shared.sum()
        pool(s, "all", reacting, best, r0)
        pool(s, "shared", reacting & shared[:, None], best, r0)
    seconds = time.perf_counter() - start
    print(
        f"seed {args.seed}, {args.episodes} episodes, {done} samples, up to {args.counterfactuals} goals "
        f"each, {seconds:.0f} s; goals sharing their endpoint cell (< {args.token_m:g} m): "
        f"{s['goals_shared'] / max(s['goals'], 1):.3f} of {int(s['goals'])}"
    )
    for name in ("all", "shared"):
        if s[name + "|r0"] > 0:
            print(
                f"  {name:6s} reacting (goal, agent) {int(s[name + '|n']):6d}  "
                f"floor RE_ratio {s[name + '|err'] / s[name + '|r0']:.3f}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
