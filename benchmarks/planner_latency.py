"""What a planner waits for, through the client (docs/PLANNERS.md, "Latency to expect").

    .venv/bin/python benchmarks/planner_latency.py [--bag bags/demo_sim] [--seconds 40]
        [--query-period 1.0] [--model PATH] [--out FILE.json]

Starts ``pdpp-predictor`` as its own process (its own ROS domain, the shipped model unless
``--model``), publishes the bag's inputs at 1x with wall-clock stamps, and in this process a
planner node with :class:`pdpp_ros.ros.client.PredictorClient` (MultiThreadedExecutor)
measures: update latency = arrival of a complete ``PlannerUpdate`` (intentions + what-if +
risk) minus the stamp of the odometry that triggered it; query latency = ``query_async`` to the
complete answer (scenes + risk) for two endpoints near the ego, once per ``--query-period``.
Prints p50 / p95 / max and the load average (the machine's other work shows in the numbers).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
NS = "/pdpp_predictor"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bag", type=Path, default=REPO / "bags" / "demo_sim")
    p.add_argument("--seconds", type=float, default=40.0)
    p.add_argument("--query-period", type=float, default=1.0)
    p.add_argument("--model", type=Path, help="checkpoint (default: the node's, the shipped model)")
    p.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = p.parse_args(argv)

    domain = 1 + (os.getpid() * 11) % 100
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import MultiThreadedExecutor
    from sensor_msgs.msg import PointCloud2
    from visualization_msgs.msg import MarkerArray

    from pdpp_ros.ros import bags, convert, outputs
    from pdpp_ros.ros.client import PredictorClient

    cmd = [str(Path(sys.executable).parent / "pdpp-predictor"), "--ros-args"]
    if args.model:
        cmd += ["-p", f"model:={args.model}"]
    log = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)  # noqa: SIM115
    node_proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))
    rclpy.init(domain_id=domain)
    node = rclpy.create_node("planner_latency")
    updates: list[float] = []
    client = PredictorClient(node, on_update=lambda u: updates.append(time.time() - u.stamp))
    qos = {bags.MAP_TOPIC: outputs.LATCHED_1.rclpy()}
    types = {bags.TRACKS_TOPIC: PointCloud2, bags.EGO_TOPIC: Odometry, bags.MAP_TOPIC: MarkerArray}
    topic = {bags.TRACKS_TOPIC: "tracks", bags.EGO_TOPIC: "ego_odometry", bags.MAP_TOPIC: "map"}
    pubs = {
        t: node.create_publisher(types[t], f"{NS}/input/{topic[t]}", qos.get(t, outputs.RELIABLE_10.rclpy()))
        for t in types
    }
    executor = MultiThreadedExecutor(num_threads=3)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    queries: list[tuple[str, float]] = []
    try:
        if not client.wait_for_predictor(90.0):
            print(f"no predictor within 90 s; its log: {log.name}", file=sys.stderr)
            return 1
        messages = list(bags.read_bag(args.bag, topics=list(types)))
        t0, start = messages[0].stamp_ns, time.time() + 0.5
        next_query = start + 5.0  # after the model's first predictions
        for m in messages:
            due = start + (m.stamp_ns - t0) * 1e-9
            if due - start > args.seconds:
                break
            while time.time() < due:
                time.sleep(0.001)
            now = time.time()
            for h in [mk.header for mk in m.msg.markers] if m.topic == bags.MAP_TOPIC else [m.msg.header]:
                h.stamp = convert.time_msg(now)
            pubs[m.topic].publish(m.msg)
            latest = client.latest()
            if now >= next_query and latest is not None:
                next_query = now + args.query_period
                ego = latest.prediction.scenes[0, 0, 0, 0]
                fut = client.query_async(np.array([ego + [8.0, 2.0], ego + [6.0, -4.0]]), timeout_s=5.0)
                fut.add_done_callback(lambda r: queries.append((r.status, r.latency_s)))
        time.sleep(5.0)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        node_proc.send_signal(signal.SIGINT)
        try:
            node_proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            node_proc.kill()
    upd = np.array(updates[3:]) * 1e3  # the first few: the model warming up
    ok = np.array([lat for status, lat in queries if status == "ok"]) * 1e3

    def stats(x: np.ndarray) -> dict[str, float]:
        if not len(x):
            return {"n": 0}
        return {
            "n": len(x),
            "p50": float(np.percentile(x, 50)),
            "p95": float(np.percentile(x, 95)),
            "max": float(x.max()),
        }

    report = {
        "load_average": os.getloadavg()[0],
        "update_ms": stats(upd),
        "query_ms": stats(ok),
        "queries": len(queries),
        "queries_ok": len(ok),
    }
    print(f"load average {report['load_average']:.1f}")
    for name in ("update_ms", "query_ms"):
        s = report[name]
        if s["n"]:
            print(f"{name}: n {s['n']}, p50 {s['p50']:.0f}, p95 {s['p95']:.0f}, max {s['max']:.0f}")
    print(f"queries: {report['queries_ok']} of {report['queries']} answered")
    if args.out:
        args.out.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
