"""How fast the CONTRACT.md metrics score predictions (the replay needs 20+ per second).

    .venv/bin/python benchmarks/metrics_speed.py [--agents 16] [--scenes 6] [--repeats 50]

One "prediction" = K_scene joint scenes of N agents over T_f steps for one intention, scored
against ground truth with 64 hard map pieces of 10 points, one sample at a time (the replay's
path, :func:`score_scenes`) and in batches of 64 (the eval path, :func:`score_batch`).
Agents are packed into a 40 m square, so many pairs are near: a pessimistic case.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pdpp_ros.evaluate.metrics import score_batch, score_scenes


def make_case(rng: np.random.Generator, b: int, s: int, n: int, t: int = 10, p: int = 64, length: int = 10):
    start = rng.uniform(-20, 20, (b, 1, n, 1, 2))
    vel = rng.uniform(-2, 2, (b, s, n, 1, 2))
    scenes = start + vel * 0.4 * np.arange(1, t + 1)[:, None]
    current = np.concatenate([start[:, 0, :, 0], np.ones((b, n, 1)), np.zeros((b, n, 5))], -1)
    hard = rng.uniform(-30, 30, (b, p, 1, 2)) + np.arange(length)[:, None] * np.array([1.0, 0.0])
    return {
        "scenes": scenes,
        "probs": rng.dirichlet(np.ones(s), b),
        "future": scenes[:, 0] + rng.normal(0, 0.5, (b, n, t, 2)),
        "future_mask": np.ones((b, n, t), bool),
        "agent_mask": np.ones((b, n), bool),
        "agent_class": rng.integers(0, 5, (b, n)),
        "agent_size": np.tile([4.5, 1.9], (b, n, 1)),
        "current": current,
        "map_hard": hard,
        "map_hard_mask": np.ones((b, p, length), bool),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=16)
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    rng = np.random.default_rng(0)

    one = make_case(rng, 1, args.scenes, args.agents)
    single = {k: v[0] for k, v in one.items()}
    score_scenes(**{k: single[k] for k in single if k != "agent_mask"}, agent_mask=single["agent_mask"])
    start = time.perf_counter()
    for _ in range(args.repeats):
        score_scenes(**{k: single[k] for k in single if k != "agent_mask"}, agent_mask=single["agent_mask"])
    per_one = (time.perf_counter() - start) / args.repeats

    batch = make_case(rng, 64, args.scenes, args.agents)
    score_batch(**batch)
    reps = max(1, args.repeats // 10)
    start = time.perf_counter()
    for _ in range(reps):
        score_batch(**batch)
    per_batch = (time.perf_counter() - start) / reps
    print(
        f"N={args.agents} agents, S={args.scenes} scenes, T=10, 64 hard pieces: "
        f"score_scenes {per_one * 1e3:.2f} ms ({1 / per_one:.0f} predictions/s); "
        f"score_batch(64) {per_batch * 1e3:.1f} ms ({64 / per_batch:.0f} samples/s)"
    )


if __name__ == "__main__":
    main()
