"""End-to-end latency of the running node against the model alone, on the same inputs.

    .venv/bin/python benchmarks/node_latency.py [--model PATH] [--seconds 30] [--agents 16] [--out FILE.json]

Starts ``pdpp-predictor`` as its own process (its own ROS domain), publishes tracks and ego
odometry at 25 Hz with wall-clock stamps, and measures, in this process, the time from the
odometry stamp to the arrival of the what-if cloud it triggered (conversion, history, model,
serialisation and DDS, both ways). Then it feeds the same inputs to the pipeline in-process
and times ``PDPP.predict`` alone on every triggered snapshot. Prints percentiles and the
share of the end-to-end time spent outside the model. Last, the same feed goes to a
do-nothing rclpy subscriber in another process (``--floor-seconds``): the stamp-to-callback
time of one hop, the floor that rclpy and DDS put under any node. Goals (issue 5, 2-core CPU):
p95 end-to-end <= 100 ms; outside the model <= 25 % of the model time.

Like the node tests this script talks to a real graph, so it imports rclpy (the package's
code outside ``pdpp_ros/ros`` does not).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
NS = "/pdpp_predictor"


def make_frames(seconds: float, rate_hz: float, agents: int, seed: int = 0):
    """Ego driving through a lot, ``agents - 1`` others within 25 m: (map, per-frame generator)."""
    from pdpp_ros.schema import MapPolylines, WorldFrame

    rng = np.random.default_rng(seed)
    others = agents - 1
    start = rng.uniform(-12, 12, size=(others, 2))  # all stay within radius_m of the ego
    heading = rng.uniform(-math.pi, math.pi, size=others)
    speed = rng.uniform(0.0, 1.5, size=others)
    world_map = MapPolylines(
        soft=[np.array([[x, -30.0], [x, 30.0]]) for x in np.arange(-30.0, 31.0, 3.0)],
        hard=[np.array([[-30.0, y], [30.0, y]]) for y in (-12.0, 12.0)],
    )

    def frame(t: float) -> WorldFrame:
        vel = speed[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
        xy = start + vel * (t % 8.0)  # wrap so agents stay near the ego for long runs
        ego_xy = np.array([1.0 * (t % 8.0) - 4.0, 0.0])
        return WorldFrame(
            stamp=t,
            ids=np.arange(agents),
            classes=np.ones(agents, np.int64),
            xy=np.vstack([ego_xy, xy]),
            yaw=np.concatenate([[0.0], heading]),
            velocity=np.vstack([[1.0, 0.0], vel]),
            sizes=np.tile([4.5, 1.8], (agents, 1)),
            ego_row=0,
        )

    return world_map, frame


def percentiles(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, np.float64)
    if len(a) == 0:
        return {"n": 0}
    return {
        "n": int(len(a)),
        "p50": float(np.percentile(a, 50)),
        "p90": float(np.percentile(a, 90)),
        "p95": float(np.percentile(a, 95)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


def resolve_model(path: str | None, tmp: Path) -> tuple[Path, str]:
    from pdpp_ros.paths import default_model_path

    if path:
        return Path(path), "given"
    shipped = default_model_path()
    if shipped.exists():
        return shipped, "shipped"
    from pdpp_ros.model.pdpp import PDPP

    out = tmp / "random_default_config.pt"
    PDPP.from_config().save(out)  # the default (paper-sized) config, untrained: same cost
    return out, "random init, default ModelConfig (no shipped model yet)"


def bare_subscriber(domain: int, seconds: float, out: Path) -> None:
    """A do-nothing rclpy subscriber to the same two inputs (the rclpy + DDS floor of one hop)."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import PointCloud2

    from pdpp_ros.ros.node import RELIABLE_10

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node("pdpp_predictor", context=ctx)
    ages: list[float] = []
    clock = node.get_clock()

    def on_ego(msg) -> None:
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        ages.append((clock.now().nanoseconds - stamp) * 1e-6)

    node.create_subscription(PointCloud2, f"{NS}/input/tracks", lambda m: None, RELIABLE_10)
    node.create_subscription(Odometry, f"{NS}/input/ego_odometry", on_ego, RELIABLE_10)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    out.write_text(json.dumps(ages[25:]), encoding="utf-8")  # skip discovery and warm-up
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def run_node_benchmark(
    model: Path, seconds: float, agents: int, rate_hz: float, domain: int, log: Path, bare: bool = False
) -> dict:
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import PointCloud2
    from visualization_msgs.msg import MarkerArray

    from pdpp_ros.ros import convert
    from pdpp_ros.ros.node import LATCHED_1, RELIABLE_10

    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1")
    if bare:  # the same feed to a do-nothing subscriber instead of the node
        cmd = [sys.executable, __file__, "--bare-subscriber", str(log.with_suffix(".json"))]
        cmd += ["--seconds", str(seconds + 4.0), "--domain", str(domain)]
    else:
        cmd = [str(Path(sys.executable).parent / "pdpp-predictor"), "--ros-args", "-p", f"model:={model}"]
        cmd += ["-p", "diagnostics_period_s:=0.5", "-p", f"max_agents:={agents}"]
    with open(log, "w", encoding="utf-8") as logf:
        proc = subprocess.Popen(cmd, env=env, stdout=logf, stderr=subprocess.STDOUT)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("pdpp_latency_bench", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    arrivals: list[tuple[int, float]] = []  # (stamp ns, arrival wall time)
    model_ms: list[tuple[float, float, str | None]] = []  # (model, in-node latency, prediction count)
    replaced = [0]
    stages: list[dict[str, float]] = []
    paired_stamps: list[int] = []  # the prediction each diagnostics sample describes
    node.create_subscription(
        PointCloud2,
        f"{NS}/output/whatif",
        lambda m: arrivals.append((convert.to_nsec(m.header.stamp), time.time())),
        RELIABLE_10,
    )

    def on_diag(msg) -> None:
        got = convert.diagnostic_values(msg, "pdpp_predictor")
        if got and got[1].get("model_ms", "nan") != "nan":
            # The same prediction's model time and receipt-to-publish time, paired.
            pair = (float(got[1]["model_ms"]), float(got[1]["latency_ms"]), got[1].get("predictions"))
            if not model_ms or model_ms[-1][2] != pair[2]:
                model_ms.append(pair)
                sec, _, nsec = got[1].get("last_prediction_stamp", "0.0").partition(".")
                paired_stamps.append(int(sec) * 10**9 + int(nsec or 0))
                keys = ("input_age_ms", "wait_ms", "predict_ms", "publish_ms")
                stages.append({k: float(got[1][k]) for k in keys if k in got[1]})
            replaced[0] = int(got[1].get("triggers_replaced", 0))

    from diagnostic_msgs.msg import DiagnosticArray

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    pub_tracks = node.create_publisher(PointCloud2, f"{NS}/input/tracks", RELIABLE_10)
    pub_ego = node.create_publisher(Odometry, f"{NS}/input/ego_odometry", RELIABLE_10)
    pub_map = node.create_publisher(MarkerArray, f"{NS}/input/map", LATCHED_1)
    world_map, frame_at = make_frames(seconds, rate_hz, agents)
    fed: list = []
    try:
        end = time.monotonic() + 60.0
        while time.monotonic() < end and pub_ego.get_subscription_count() == 0:
            ex.spin_once(timeout_sec=0.05)
        if pub_ego.get_subscription_count() == 0:
            raise RuntimeError(f"the node did not come up; see {log}")
        pub_map.publish(convert.map_to_markers(world_map, time.time(), "map"))
        t_start = time.time()
        warm_until = t_start + 2.0  # the first predictions pay for lazy initialisation
        period = 1.0 / rate_hz
        k = 0
        while time.time() - t_start < seconds + 2.0:
            now = time.time()
            f = frame_at(now - t_start)
            stamp = convert.time_msg(now)
            rows = f.others()
            ego = f.ego_state()
            pub_tracks.publish(convert.tracks_to_cloud(stamp, "map", rows))
            pub_ego.publish(convert.ego_to_odometry(stamp, "map", "base_link", ego))
            fed.append((convert.to_sec(stamp), rows, ego))
            k += 1
            next_t = t_start + k * period
            while time.time() < next_t:
                ex.spin_once(timeout_sec=max(0.0, next_t - time.time()))
        deadline = time.time() + 2.0
        while time.time() < deadline:
            ex.spin_once(timeout_sec=0.05)
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        if bare:  # it stops by itself once it has written its figures
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                pass
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    if bare:
        out = log.with_suffix(".json")
        return {"ages_ms": json.loads(out.read_text()) if out.exists() else []}
    e2e = [(arr - ns * 1e-9) * 1e3 for ns, arr in arrivals if ns * 1e-9 >= warm_until]
    # Everything but the model, per prediction: its end-to-end time minus its model time.
    e2e_at = {ns: (arr - ns * 1e-9) * 1e3 for ns, arr in arrivals if ns * 1e-9 >= warm_until}
    outside = [
        (e2e_at[ns] - m, (e2e_at[ns] - m) / m)
        for (m, _, _), ns in zip(model_ms, paired_stamps, strict=True)
        if ns in e2e_at and m > 0
    ]
    return {
        "e2e_ms": e2e,
        "node_model_ms": [m for m, _, _ in model_ms[4:]],
        "node_outside_ms": [lat - m for m, lat, _ in model_ms[4:]],
        "node_stages": stages[4:],
        "outside_paired_ms": [o for o, _ in outside],
        "outside_paired_ratio": [r for _, r in outside],
        "node_outside_ratio": [(lat - m) / m for m, lat, _ in model_ms[4:] if m > 0],
        "fed": fed,
        "map": world_map,
        "predictions": len(arrivals),
        "triggers_replaced": replaced[0],
    }


def model_only(model: Path, fed: list, world_map, agents: int, repeats: int) -> dict:
    """The same inputs through the pipeline in-process: model time, and pipeline time without it."""
    import torch

    from pdpp_ros.ros.pipeline import Pipeline, PipelineConfig
    from pdpp_ros.schema import collate

    torch.set_num_threads(1)  # as the node (torch_threads = 1)
    pipe = Pipeline.load(model, PipelineConfig(max_agents=agents))
    pipe.set_map(world_map)
    snaps = []
    prep_ms: list[float] = []
    for stamp, rows, ego in fed:
        t0 = time.perf_counter()
        pipe.update_tracks(stamp, rows)
        snap = pipe.on_ego(stamp, ego)
        if snap is not None:
            collate([pipe.sample(snap)])
            prep_ms.append((time.perf_counter() - t0) * 1e3)
            snaps.append(snap)
    snaps = snaps[-repeats:]
    batches = [collate([pipe.sample(s)]) for s in snaps]
    for b in batches[:3]:
        pipe.model.predict(b)  # warm-up
    times = []
    for b in batches:
        t0 = time.perf_counter()
        out = pipe.model.predict(b)
        times.append((time.perf_counter() - t0) * 1e3)
    total = []
    for s in snaps:
        t0 = time.perf_counter()
        pipe.predict_snapshot(s)
        total.append((time.perf_counter() - t0) * 1e3)
    return {
        "model_ms": times,
        "pipeline_ms": total,
        "prep_ms": prep_ms,
        "agents": int(out.agent_mask.sum()),
        "k_intent": int(out.intent_xy.shape[1]),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--model", help="checkpoint (default: the shipped model, else a random default-config one)"
    )
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--agents", type=int, default=16, help="agents per prediction, ego included")
    ap.add_argument("--rate-hz", type=float, default=25.0, help="input rate (tracks and odometry)")
    ap.add_argument("--domain", type=int, default=1 + os.getpid() % 100)
    ap.add_argument("--out", type=Path, help="write the figures as JSON here")
    ap.add_argument(
        "--floor-seconds", type=float, default=10.0, help="feed a do-nothing subscriber this long (0: skip)"
    )
    ap.add_argument("--bare-subscriber", type=Path, help=argparse.SUPPRESS)  # the floor's own process
    args = ap.parse_args(argv)
    if args.bare_subscriber:
        bare_subscriber(args.domain, args.seconds, args.bare_subscriber)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        model, origin = resolve_model(args.model, Path(tmp))
        node = run_node_benchmark(
            model, args.seconds, args.agents, args.rate_hz, args.domain, Path(tmp) / "node.log"
        )
        if not node["e2e_ms"]:
            print((Path(tmp) / "node.log").read_text(encoding="utf-8"), file=sys.stderr)
            print("no predictions arrived", file=sys.stderr)
            return 1
        alone = model_only(model, node["fed"], node["map"], args.agents, repeats=len(node["e2e_ms"]))
        floor = (
            run_node_benchmark(
                model, args.floor_seconds, args.agents, args.rate_hz, args.domain, Path(tmp) / "b.log", True
            )["ages_ms"]
            if args.floor_seconds > 0
            else []
        )
    e2e, mod = percentiles(node["e2e_ms"]), percentiles(alone["model_ms"])
    node_mod = percentiles(node["node_model_ms"])
    outside = e2e["p50"] - mod["p50"]
    paired = percentiles(node["outside_paired_ratio"])
    report = {
        "model": str(model),
        "model_origin": origin,
        "agents": alone["agents"],
        "k_intent": alone["k_intent"],
        "predictions": node["predictions"],
        "triggers_replaced": node["triggers_replaced"],
        "cpu_count": os.cpu_count(),
        "load_avg_1m": os.getloadavg()[0],
        "end_to_end_ms": e2e,
        "model_only_ms": mod,
        "node_reported_model_ms": node_mod,
        "node_outside_model_ms": percentiles(node["node_outside_ms"]),
        "node_outside_over_model": percentiles(node["node_outside_ratio"]),
        **{
            f"node_{k}": percentiles([st[k] for st in node["node_stages"] if k in st])
            for k in ("input_age_ms", "wait_ms", "predict_ms", "publish_ms")
        },
        "dds_floor_ms": percentiles(floor),
        "pipeline_ms": percentiles(alone["pipeline_ms"]),
        "history_and_sample_ms": percentiles(alone["prep_ms"]),
        "outside_model_ms_p50": outside,
        "outside_over_model_p50": outside / mod["p50"],
        "outside_paired_ms": percentiles(node["outside_paired_ms"]),
        "outside_paired_over_model": paired,
        "goals": {
            "p95_e2e_le_100ms": e2e["p95"] <= 100.0,
            # Judged per prediction (end-to-end minus that prediction's own model time): the
            # machine is shared, so model times measured at another moment do not compare.
            "outside_le_25pct_of_model": bool(paired.get("n")) and paired["p50"] <= 0.25,
        },
    }
    print(f"model: {model} ({origin}); {report['agents']} agents, K_intent = {report['k_intent']}")
    print(f"machine: {os.cpu_count()} CPUs, 1-min load average {report['load_avg_1m']:.2f} (shared)")
    print(f"{'':24s} {'n':>4s} {'p50':>8s} {'p90':>8s} {'p95':>8s} {'p99':>8s} {'max':>8s}  (ms)")
    for name, key in (
        ("end-to-end (DDS)", "end_to_end_ms"),
        ("model only", "model_only_ms"),
        ("model, inside the node", "node_reported_model_ms"),
        ("node, outside the model", "node_outside_model_ms"),
        ("odometry stamp -> node", "node_input_age_ms"),
        ("  same, bare subscriber", "dds_floor_ms"),
        ("  trigger -> inference", "node_wait_ms"),
        ("  snapshot + prediction", "node_predict_ms"),
        ("  build + publish", "node_publish_ms"),
        ("pipeline (in-process)", "pipeline_ms"),
        ("history + sample + batch", "history_and_sample_ms"),
    ):
        p = report[key]
        if p.get("n"):
            cols = " ".join(f"{p[k]:8.2f}" for k in ("p50", "p90", "p95", "p99", "max"))
            print(f"{name:24s} {p['n']:4d} {cols}")
    print(
        f"outside the model, per prediction (end-to-end minus its model time, n={paired.get('n', 0)}): "
        + (
            f"p50 {100 * paired['p50']:.0f}%, p90 {100 * paired['p90']:.0f}% of the model time"
            if paired.get("n")
            else "-"
        )
    )
    print(
        f"(p50 end-to-end - p50 model-only, measured at different moments: {outside:.2f} ms); "
        f"goals: p95 <= 100 ms {'met' if report['goals']['p95_e2e_le_100ms'] else 'NOT met'}, "
        f"outside <= 25% {'met' if report['goals']['outside_le_25pct_of_model'] else 'NOT met'}"
    )
    r = report["node_outside_over_model"]
    if r.get("n"):
        print(
            f"inside the node, paired per prediction (receipt -> publish minus the model): "
            f"p50 {100 * r['p50']:.0f}%, p90 {100 * r['p90']:.0f}% of the model time"
        )
    if args.out:
        args.out.write_text(json.dumps(report, indent=2), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
