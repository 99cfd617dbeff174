"""An example planner: which ego intention is both likely and safe?

Subscribes to a running ``pdpp_predictor`` through :class:`pdpp_ros.ros.client.PredictorClient`,
queries two endpoints of its own every ``--period`` seconds (straight ahead and off to the
left of the ego, from the odometry the predictor gets), and prints a live table per update:
every intention's probability, conflict probability and clearance, its score
``prob * (1 - conflict_prob)``, the chosen one (✓), then the two queried endpoints.

    pdpp-choose-intention [--predictor /pdpp_predictor] [--period 3] [--duration 0] [--tables 0]
    python examples/choose_intention.py ...        (the same, from a checkout)

Stops after ``--duration`` seconds or ``--tables`` tables, whichever comes first (0: on
Ctrl-C). Exit code 0; 2 when no predictor appears within ``--wait`` seconds.
docs/PLANNERS.md walks through it.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time

import numpy as np

TICK = "\u2713"
HEADER = (
    f"{'intention':>10} {'x':>8} {'y':>8} {'prob':>6} {'conflict':>8} {'clearance':>10} {'score':>6} chosen"
)


def choose(prob: np.ndarray, conflict_prob: np.ndarray) -> int:
    """The intention maximising ``prob * (1 - conflict_prob)`` (ties: the more likely one)."""
    score = np.asarray(prob, np.float64) * (1.0 - np.asarray(conflict_prob, np.float64))
    return int(np.argmax(np.where(np.isfinite(score), score, -np.inf)))


def own_endpoints(x: float, y: float, yaw: float, ahead: float, side: float) -> np.ndarray:
    """Two endpoints of the planner's own: ``ahead`` metres straight on, and ``ahead`` on and
    ``side`` to the left (world frame, from the ego pose)."""
    c, s = math.cos(yaw), math.sin(yaw)
    forward, left = np.array([c, s]), np.array([-s, c])
    here = np.array([x, y])
    return np.stack([here + ahead * forward, here + ahead * forward + side * left])


def _num(v: float, fmt: str) -> str:
    return format(v, fmt) if np.isfinite(v) else "-"


def format_table(update, answer, names: tuple[str, ...] = ("ahead", "left")) -> str:
    """The live table of one update (and the answer to the planner's last query)."""
    risk, pred = update.risk, update.prediction
    lines = [
        f"stamp {update.stamp:.3f} s: {len(pred.intent_prob)} intentions, {pred.scenes.shape[1]} scenes, "
        f"{pred.num_agents} agents",
        HEADER,
    ]
    if risk is None:
        lines.append("  (no intention_risk from this predictor: a v1 node)")
        return "\n".join(lines)
    best = choose(risk.prob, risk.conflict_prob)
    for k in range(len(risk)):
        score = risk.prob[k] * (1.0 - risk.conflict_prob[k])
        lines.append(
            f"{k:>10d} {risk.intent_xy[k, 0]:8.2f} {risk.intent_xy[k, 1]:8.2f} {risk.prob[k]:6.3f} "
            f"{risk.conflict_prob[k]:8.3f} {risk.min_clearance_m[k]:8.2f} m {score:6.3f} "
            f"{TICK if k == best else ''}".rstrip()
        )
    lines.append(f"chosen: intention {best} (score {risk.prob[best] * (1 - risk.conflict_prob[best]):.3f})")
    if answer is None:
        lines.append("query: none sent yet")
    elif not answer.ok:
        lines.append(f"query: {answer.status} ({answer.reason})")
    else:
        lines.append(f"query: ok in {answer.latency_s * 1e3:.0f} ms")
        q = answer.risk
        for j in range(len(answer.endpoints)):
            name = names[j] if j < len(names) else f"q{j}"
            conflict = q.conflict_prob[j] if q is not None else float("nan")
            clearance = q.min_clearance_m[j] if q is not None else float("nan")
            lines.append(
                f"{name:>10} {answer.endpoints[j, 0]:8.2f} {answer.endpoints[j, 1]:8.2f} {'-':>6} "
                f"{_num(conflict, '8.3f'):>8} {_num(clearance, '8.2f'):>8} m {'-':>6}"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pdpp-choose-intention", description=__doc__.split("\n\n")[0])
    p.add_argument("--predictor", default="/pdpp_predictor", help="the predictor's node name")
    p.add_argument("--world-frame", default="map", help="the predictor's world_frame parameter")
    p.add_argument("--period", type=float, default=3.0, help="seconds between own queries")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for a query's answer")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: never)")
    p.add_argument("--tables", type=int, default=0, help="stop after printing this many tables (0: never)")
    p.add_argument("--wait", type=float, default=60.0, help="seconds to wait for the predictor")
    p.add_argument("--ahead", type=float, default=10.0, help="metres ahead of the ego to query")
    p.add_argument("--side", type=float, default=5.0, help="metres to the left of that for the 2nd query")
    args = p.parse_args(argv)

    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from pdpp_ros.ros import convert, outputs
    from pdpp_ros.ros.client import PredictorClient

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("pdpp_choose_intention", context=context)
    client = PredictorClient(node, args.predictor, world_frame=args.world_frame)
    ego: dict[str, float] = {}

    def on_odometry(msg: Odometry) -> None:  # the ego pose, from the odometry the predictor gets
        e = convert.odometry_to_ego(msg)
        ego.update(x=e.x, y=e.y, yaw=e.yaw)

    topic = f"{client.namespace}/input/ego_odometry"
    node.create_subscription(Odometry, topic, on_odometry, outputs.RELIABLE_10.rclpy())
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, name="pdpp_choose_intention_spin", daemon=True)
    spinner.start()
    start = time.monotonic()
    end = start + args.duration if args.duration > 0 else math.inf
    try:
        print(f"waiting for {client.namespace} ...", flush=True)
        if not client.wait_for_predictor(min(args.wait, end - start)):
            print(
                f"pdpp-choose-intention: no predictor {client.namespace} within {args.wait:.0f} s",
                file=sys.stderr,
            )
            return 2
        answer, last_query, update, printed = None, -math.inf, None, 0
        while time.monotonic() < end:
            fresh = client.wait_for_update(min(1.0, max(end - time.monotonic(), 0.0)), after=update)
            if fresh is None:
                continue
            update = fresh
            if time.monotonic() - last_query >= args.period and ego:
                last_query = time.monotonic()
                ends = own_endpoints(ego["x"], ego["y"], ego["yaw"], args.ahead, args.side)
                answer = client.query(ends, timeout_s=args.timeout)
            print(format_table(update, answer) + "\n", flush=True)
            printed += 1
            if printed == args.tables:
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        spinner.join(timeout=2.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
