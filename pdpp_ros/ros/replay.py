"""``pdpp-replay``: run the predictor on a contract bag and score it against the bag's own future.

Offline (default): the bag's inputs go, in bag order, through the node's prediction core
(:class:`pdpp_ros.ros.pipeline.Pipeline`: history -> ``build_sample`` -> ``PDPP.predict`` ->
world frame), as fast as the model allows: no DDS, deterministic. Every prediction is written
to the output bag as the node would publish it (``/pdpp/output/{intentions,whatif,markers,
diagnostics}``, built by :mod:`pdpp_ros.ros.convert`).

``--realtime``: the bag's input messages are published on the live topics of a running
``pdpp-predictor`` (``/pdpp_predictor/input/...``) with their original timing, and what the node
publishes is recorded into the output bag and scored the same way.

Scoring (both modes): each prediction's agents are looked up in the bag's recorded future
(the ego in its odometry, the others in the tracks, linearly interpolated at the 0.4 s steps)
and scored with :mod:`pdpp_ros.evaluate.metrics` under the ``gt`` intention (the token nearest
the true ego endpoint) and the ``top1`` intention; a constant-velocity baseline (``cv``) is
scored on the same samples. Only predictions whose ego has all ``T_f`` future steps in the bag
are scored (the last 4 s of a bag have no complete future).

Outputs are written under temporary names and renamed at the end, so a failed run never
leaves an output bag or report behind that looks complete.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pdpp_ros import geometry
from pdpp_ros.evaluate.baselines import constant_velocity_scenes
from pdpp_ros.evaluate.metrics import METRICS, MetricAccumulator, score_scenes
from pdpp_ros.ros import bags, convert
from pdpp_ros.ros.pipeline import Pipeline, PipelineConfig, Prediction, Snapshot
from pdpp_ros.schema import DataConfig, MapPolylines, Sample, build_sample

OUT = bags.OUTPUT_PREFIX
OUTPUT_TOPICS = {
    f"{OUT}/intentions": "sensor_msgs/msg/PointCloud2",
    f"{OUT}/whatif": "sensor_msgs/msg/PointCloud2",
    f"{OUT}/markers": "visualization_msgs/msg/MarkerArray",
    f"{OUT}/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}
BLOCKS = ("gt", "top1", "cv")
REPORT_KEYS = (*METRICS, "samples")
NODE_NAME = "pdpp_predictor"


class ReplayError(RuntimeError):
    """A replay that cannot run: bad bag, missing model, no live node, unusable outputs."""


# ----------------------------------------------------------------------------------------------
# Ground truth: the bag's recorded future


@dataclass
class GroundTruth:
    """Every agent's recorded states, per id: times (M,), xy (M, 2), sorted by time."""

    times: dict[int, np.ndarray]
    xy: dict[int, np.ndarray]
    max_gap_s: float = 0.5  # no interpolation across a longer gap between two records

    @classmethod
    def from_input_bag(cls, inp: bags.InputBag) -> GroundTruth:
        t_lists: dict[int, list[float]] = {}
        xy_lists: dict[int, list[np.ndarray]] = {}
        for t, rows in inp.tracks:
            for i, agent_id in enumerate(rows.ids.tolist()):
                if agent_id == inp.ego_id:
                    continue  # an ego row in the tracks is ignored, as by the node
                t_lists.setdefault(agent_id, []).append(t)
                xy_lists.setdefault(agent_id, []).append(rows.xy[i])
        t_lists[inp.ego_id] = [t for t, _ in inp.ego]
        xy_lists[inp.ego_id] = [np.array([e.x, e.y]) for _, e in inp.ego]
        times, xy = {}, {}
        for agent_id, ts in t_lists.items():
            tt = np.asarray(ts, np.float64)
            pts = np.asarray(xy_lists[agent_id], np.float64).reshape(-1, 2)
            order = np.argsort(tt, kind="stable")
            times[agent_id], xy[agent_id] = tt[order], pts[order]
        return cls(times, xy)

    def at(self, agent_ids: Sequence[int], times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World positions (N, T, 2) of the agents at ``times`` (T,) and their mask (N, T)."""
        out = np.zeros((len(agent_ids), len(times), 2))
        mask = np.zeros((len(agent_ids), len(times)), bool)
        for r, agent_id in enumerate(agent_ids):
            t = self.times.get(int(agent_id))
            if t is None or len(t) == 0:
                continue
            pts = self.xy[int(agent_id)]
            j = np.searchsorted(t, times, side="left")
            for k, tk in enumerate(times):
                jj = j[k]
                if jj < len(t) and abs(t[jj] - tk) < 1e-6:
                    out[r, k], mask[r, k] = pts[jj], True
                elif 0 < jj < len(t) and t[jj] - t[jj - 1] <= self.max_gap_s:
                    w = (tk - t[jj - 1]) / (t[jj] - t[jj - 1])
                    out[r, k], mask[r, k] = (1 - w) * pts[jj - 1] + w * pts[jj], True
        return out, mask


# ----------------------------------------------------------------------------------------------
# Scoring


@dataclass
class Scored:
    """One prediction with its sample (ego frame, ground truth filled in) and its scores."""

    pred: Prediction
    sample: Sample
    gt_intention: int
    scores: dict[str, dict[str, float]]  # block -> metric -> value
    snap: Snapshot | None = None
    data: DataConfig = field(default_factory=DataConfig)


def sample_with_future(
    snap: Snapshot,
    gt: GroundTruth,
    data: DataConfig,
    sampler: Callable[[Snapshot], Sample] | None = None,
    soft_map: bool = True,
) -> Sample:
    """The snapshot's sample (what the model saw) with the bag's recorded future as ground truth.

    ``sampler``: the pipeline's own ``Pipeline.sample`` (the model's exact sample, map pieces
    precut); without it ``build_sample`` cuts the sample, and ``soft_map=False`` leaves the soft
    map out (the metrics use only the hard one; cheaper)."""
    if sampler is not None:
        sample = sampler(snap)
    else:
        world = snap.world_map if soft_map else MapPolylines(soft=[], hard=snap.world_map.hard)
        sample = build_sample(snap.tracks, 0, world, data, source="bag", time=snap.stamp)
    times = snap.stamp + data.dt * np.arange(1, data.future_steps + 1)
    world, mask = gt.at(sample.agent_id.tolist(), times)
    local = geometry.to_local(world, sample.origin)
    sample.future = np.zeros((sample.num_agents, data.future_steps, 3), np.float32)
    sample.future[..., :2] = np.where(mask[..., None], local, 0.0)
    sample.future_mask = mask
    return sample


def score_prediction(
    pred: Prediction,
    snap: Snapshot,
    gt: GroundTruth,
    data: DataConfig,
    sampler: Callable[[Snapshot], Sample] | None = None,
) -> Scored | None:
    """Score one prediction (``None`` when the ego's recorded future is incomplete); ``sampler``
    as in :func:`sample_with_future`."""
    sample = sample_with_future(snap, gt, data, sampler, soft_map=False)
    if not sample.future_mask[0].all():
        return None
    if not np.array_equal(sample.agent_id, pred.agent_ids):
        raise ReplayError(
            f"prediction at {pred.stamp:.3f} s: agents {pred.agent_ids.tolist()} do not match the "
            f"bag's inputs at that stamp {sample.agent_id.tolist()}"
        )
    origin = sample.origin
    ego_end_world = geometry.to_world(sample.future[0, -1, :2].astype(np.float64), origin)
    k_gt = int(np.linalg.norm(pred.intent_xy - ego_end_world, axis=-1).argmin())

    def score(scenes_world: np.ndarray, probs: np.ndarray) -> dict[str, float]:
        local = geometry.to_local(scenes_world, origin)
        return score_scenes(
            local,
            probs,
            sample.future,
            sample.future_mask,
            sample.agent_class,
            sample.agent_size,
            sample.past[:, -1],
            sample.map_hard,
            sample.map_hard_mask,
            scene_mask=np.asarray(probs) > 0,
        )

    cv_local, cv_prob = constant_velocity_scenes(
        sample.past[None], np.ones((1, sample.num_agents), bool), data.future_steps, data.dt
    )
    scores = {
        "gt": score(pred.scenes[k_gt], pred.scene_prob[k_gt]),
        "top1": score(pred.scenes[0], pred.scene_prob[0]),
        "cv": score(geometry.to_world(cv_local[0], origin), cv_prob[0]),
    }
    # Without the soft map in the sample, figures rebuild it from the snapshot.
    return Scored(pred, sample, k_gt, scores, None if sampler is not None else snap, data)


def summarise(scored: Iterable[Scored]) -> dict[str, dict[str, float]]:
    """``{block: {metric: mean, samples: n}}`` over scored predictions."""
    acc = {b: MetricAccumulator() for b in BLOCKS}
    for s in scored:
        for b in BLOCKS:
            acc[b].add(s.scores[b])
    out = {}
    for b in BLOCKS:
        summary = acc[b].summary()
        out[b] = {k: summary.get(k, float("nan")) for k in REPORT_KEYS}
        out[b]["samples"] = int(summary["samples"])
    return out


# ----------------------------------------------------------------------------------------------
# Predictions: offline through the pipeline, or parsed back from a live node's messages


def output_messages(
    pred: Prediction, world_frame: str, values: dict[str, Any], markers: bool = True
) -> list[tuple[str, float, Any]]:
    """What the node publishes for one prediction, under ``/pdpp/output/...`` (``markers=False``
    leaves out the RViz markers, by far the costliest message to build)."""
    stamp = pred.stamp
    out = [
        (
            f"{OUT}/intentions",
            stamp,
            convert.intentions_to_cloud(stamp, world_frame, pred.intent_xy, pred.intent_prob),
        ),
        (f"{OUT}/whatif", stamp, convert.scenes_to_cloud(stamp, world_frame, pred.rows())),
        (f"{OUT}/diagnostics", stamp, convert.diagnostics(stamp, NODE_NAME, "OK", "replay", values)),
    ]
    if markers:
        msg = convert.prediction_markers(
            stamp, world_frame, pred.intent_xy, pred.intent_prob, pred.scenes[:, 0]
        )
        out.append((f"{OUT}/markers", stamp, msg))
    return out


@dataclass
class OfflineRun:
    pairs: list[tuple[Snapshot, Prediction]] = field(default_factory=list)
    wall_s: float = 0.0  # the whole loop: inputs, history, sample building, model, outputs
    model_s: float = 0.0  # inside PDPP.predict
    events: int = 0
    messages: list[tuple[str, float, Any]] = field(default_factory=list)  # output-bag messages


def run_offline(
    inp: bags.InputBag,
    pipeline: Pipeline,
    progress: bool = True,
    world_frame: str | None = None,
    model_name: str = "",
    markers: bool = True,
) -> OfflineRun:
    """Feed the bag's events to the pipeline in order; predict at every trigger.

    With ``world_frame`` each prediction's output messages (what the node publishes) are built
    in the loop too, into ``run.messages``, so ``wall_s`` covers all of the node's work."""
    run = OfflineRun()
    t0 = time.perf_counter()
    bar = tqdm(inp.events, desc="replay", unit="msg", disable=not progress, dynamic_ncols=True)
    for event in bar:
        run.events += 1
        if isinstance(event, bags.TracksEvent):
            pipeline.update_tracks(event.stamp, event.rows)
        elif isinstance(event, bags.MapEvent):
            pipeline.set_map(event.world_map)
        else:
            snap = pipeline.on_ego(event.stamp, event.ego)
            if snap is not None:
                pred = pipeline.predict_snapshot(snap)
                run.model_s += pred.model_ms * 1e-3
                run.pairs.append((snap, pred))
                if world_frame is not None:
                    values = {
                        "latency_ms": f"{pred.model_ms:.2f}",
                        "agents": pred.num_agents,
                        "inputs_rejected": sum(pipeline.counters.values()),
                        "model": model_name,
                    }
                    run.messages += output_messages(pred, world_frame, values, markers)
                bar.set_postfix(predictions=len(run.pairs))
    bar.close()
    run.wall_s = time.perf_counter() - t0
    return run


def snapshots_at(
    inp: bags.InputBag, config: PipelineConfig, stamps: Iterable[float]
) -> tuple[dict[int, Snapshot], Pipeline]:
    """The inputs a node had at each of ``stamps`` (ns keys), rebuilt by a model-free pipeline
    (returned too: its ``sample`` cuts the samples)."""
    wanted = {round(s * 1e9) for s in stamps}
    pipeline = Pipeline(None, config)
    out: dict[int, Snapshot] = {}
    for event in inp.events:
        if isinstance(event, bags.TracksEvent):
            pipeline.update_tracks(event.stamp, event.rows)
        elif isinstance(event, bags.MapEvent):
            pipeline.set_map(event.world_map)
        else:
            pipeline.update_ego(event.stamp, event.ego)
            key = round(event.stamp * 1e9)
            if key in wanted:
                snap = pipeline.snapshot(event.stamp)
                if snap is not None:
                    out[key] = snap
    return out, pipeline


def prediction_from_messages(intentions, whatif, dt: float) -> Prediction:
    """A :class:`Prediction` rebuilt from a node's ``intentions`` and ``whatif`` clouds."""
    ic = convert.cloud_fields(intentions)
    wc = convert.cloud_fields(whatif)
    if len(wc.get("x", ())) == 0:
        raise ReplayError("a whatif message without rows")
    ii, ss, step = (np.asarray(wc[k], np.int64) for k in ("intention", "scene", "step"))
    ids = np.asarray(wc["id"], np.int64)
    n_i, n_s, n_t = ii.max() + 1, ss.max() + 1, step.max()
    agent_ids = list(dict.fromkeys(ids.tolist()))  # order of first appearance: ego first
    col = {a: k for k, a in enumerate(agent_ids)}
    nn = np.array([col[a] for a in ids.tolist()])
    scenes = np.zeros((n_i, n_s, len(agent_ids), n_t, 2))
    yaw = np.zeros((n_i, n_s, len(agent_ids), n_t))
    scenes[ii, ss, nn, step - 1, 0] = wc["x"]
    scenes[ii, ss, nn, step - 1, 1] = wc["y"]
    yaw[ii, ss, nn, step - 1] = wc["yaw"]
    scene_prob = np.zeros((n_i, n_s))
    scene_prob[ii, ss] = wc["scene_prob"]
    order = np.argsort(np.asarray(ic["intention"], np.int64))
    intent_xy = np.stack([ic["x"], ic["y"]], -1).astype(np.float64)[order]
    return Prediction(
        stamp=convert.to_sec(whatif.header.stamp),
        intent_xy=intent_xy,
        intent_prob=np.asarray(ic["prob"], np.float64)[order],
        scenes=scenes,
        yaw=yaw,
        scene_prob=scene_prob,
        agent_ids=np.asarray(agent_ids, np.int64),
        origin=np.zeros(3),
        dt=dt,
    )


# ----------------------------------------------------------------------------------------------
# Live: publish with the original timing, record the node's outputs


@dataclass
class LiveRun:
    """What a live node published: ``received[key]`` = [(monotonic receive time, msg)] for
    ``intentions``, ``whatif``, ``markers``, ``diagnostics``; the clock that maps receive times
    back onto the bag's time line (``bag_time = bag_t0 + (t - start) * rate``)."""

    received: dict[str, list[tuple[float, Any]]]
    start: float
    bag_t0: float
    rate: float

    def bag_time(self, t: float) -> float:
        return self.bag_t0 + (t - self.start) * self.rate

    def messages(self) -> list[tuple[str, float, Any]]:
        """Everything received as output-bag messages, logged at their bag time of arrival."""
        return [(f"{OUT}/{key}", self.bag_time(t), m) for key, got in self.received.items() for t, m in got]


def run_live(
    bag: Path, node_name: str, rate: float, wait_s: float, drain_s: float, progress: bool
) -> LiveRun:
    """Publish the bag's input messages to ``/<node_name>/input/...`` with their original timing
    (scaled by ``rate``) and record what the node publishes."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import PointCloud2
    from visualization_msgs.msg import MarkerArray

    from pdpp_ros.ros.node import LATCHED_1, RELIABLE_1, RELIABLE_10

    ns = "/" + node_name.strip("/")
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    received: dict[str, list[tuple[float, Any]]] = {
        k: [] for k in ("intentions", "whatif", "markers", "diagnostics")
    }
    try:
        node = rclpy.create_node("pdpp_replay", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        pubs = {
            bags.TRACKS_TOPIC: node.create_publisher(PointCloud2, f"{ns}/input/tracks", RELIABLE_10),
            bags.EGO_TOPIC: node.create_publisher(Odometry, f"{ns}/input/ego_odometry", RELIABLE_10),
            bags.MAP_TOPIC: node.create_publisher(MarkerArray, f"{ns}/input/map", LATCHED_1),
        }

        def keep(key: str):
            return lambda msg: received[key].append((time.monotonic(), msg))

        for key, mtype, qos in (
            ("intentions", PointCloud2, RELIABLE_10),
            ("whatif", PointCloud2, RELIABLE_10),
            ("markers", MarkerArray, RELIABLE_1),
        ):
            node.create_subscription(mtype, f"{ns}/output/{key}", keep(key), qos)
        node.create_subscription(DiagnosticArray, "/diagnostics", keep("diagnostics"), 10)

        def spin_until(cond, timeout: float) -> bool:
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                if cond():
                    return True
                executor.spin_once(timeout_sec=0.01)
            return cond()

        matched = spin_until(
            lambda: (
                all(p.get_subscription_count() > 0 for p in pubs.values())
                and node.count_publishers(f"{ns}/output/whatif") > 0
            ),
            wait_s,
        )
        if not matched:
            raise ReplayError(
                f"no running {node_name} found within {wait_s:.0f} s (start `pdpp-predictor` in the same "
                f"ROS_DOMAIN_ID; its inputs are {ns}/input/...)"
            )
        messages = list(bags.read_bag(bag, topics=list(bags.INPUT_TYPES)))
        if not messages:
            raise ReplayError(f"{bag}: no input messages")
        t_bag0 = messages[0].stamp_ns
        start = time.monotonic() + 0.2
        for m in tqdm(messages, desc="realtime replay", unit="msg", disable=not progress, dynamic_ncols=True):
            due = start + (m.stamp_ns - t_bag0) * 1e-9 / rate
            while True:
                left = due - time.monotonic()
                if left <= 0:
                    break
                executor.spin_once(timeout_sec=min(left, 0.01))
            pubs[m.topic].publish(m.msg)
        # Let the node finish its last predictions: until no output arrives for drain_s.
        count = len(received["whatif"])
        end = time.monotonic() + drain_s
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
            if len(received["whatif"]) != count:
                count = len(received["whatif"])
                end = time.monotonic() + drain_s
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    return LiveRun(received, start, t_bag0 * 1e-9, rate)


def live_predictions(live: LiveRun, dt: float) -> list[Prediction]:
    """Pair the node's intentions and whatif clouds by stamp and rebuild the predictions."""
    intents = {convert.to_nsec(m.header.stamp): m for _, m in live.received["intentions"]}
    preds = []
    for _, w in live.received["whatif"]:
        key = convert.to_nsec(w.header.stamp)
        if key in intents and w.width > 0:
            preds.append(prediction_from_messages(intents[key], w, dt))
    preds.sort(key=lambda p: p.stamp)
    return preds


# ----------------------------------------------------------------------------------------------
# Reports and figures


def format_report(summary: dict[str, dict[str, float]], meta: dict[str, Any], style: str = "markdown") -> str:
    """The metric table (gt, top1 and constant velocity) with a short header."""
    from pdpp_ros.evaluate.tables import format_table

    labels = {
        "gt": "ParkDiffusion++ (gt intention)",
        "top1": "ParkDiffusion++ (top-1 intention)",
        "cv": "Constant velocity",
    }
    rows = [(labels[b], summary[b]) for b in ("cv", "gt", "top1")]
    table = format_table(rows, list(REPORT_KEYS), style=style, first_header="Predictor")
    head = (
        f"Replay of `{meta['bag']}` ({meta['mode']}), model `{meta['model']}`: "
        f"{meta['predictions']} predictions, {meta['scored']} scored against the bag's recorded future."
    )
    if style == "markdown":
        return f"# pdpp-replay report\n\n{head}\n\n{table}\n"
    return f"{head}\n{table}\n"


def figure_sample(s: Scored) -> Sample:
    """The scored sample with the whole map (scoring leaves the soft map out)."""
    if s.snap is None:
        return s.sample
    full = build_sample(s.snap.tracks, 0, s.snap.world_map, s.data, source="bag", time=s.snap.stamp)
    return dataclasses.replace(full, future=s.sample.future, future_mask=s.sample.future_mask)


def draw_whatif_panels(s: Scored, panels: int = 4, t0: float = 0.0):
    """The paper's Fig. 3 for one prediction: the most likely intention, then the next
    ``panels - 1`` intentions, each with every agent's top scene under it (ego frame, metres).

    Ego solid black, others grey; past blue, recorded future red, predicted green; the
    panel's intention is a star (red for the most likely, green for the others).
    """
    import matplotlib.pyplot as plt

    from pdpp_ros.schema import AgentClass

    sample = figure_sample(s)
    local = geometry.to_local(s.pred.scenes, sample.origin)  # (I, S, N, T, 2)
    intents = geometry.to_local(s.pred.intent_xy, sample.origin)
    n_i = min(panels, local.shape[0])
    fig, axes = plt.subplots(1, n_i, figsize=(4.2 * n_i, 4.2), squeeze=False)
    past, pmask = sample.past[..., :2], sample.past_mask
    fut, fmask = sample.future[..., :2], sample.future_mask
    span = np.concatenate([past[pmask], fut[fmask], local[:n_i, 0].reshape(-1, 2), intents[:n_i]])
    lo, hi = span.min(0) - 4.0, span.max(0) + 4.0
    for k, ax in enumerate(axes[0]):
        for piece, m in zip(sample.map_soft, sample.map_soft_mask, strict=True):
            if m.sum() > 1:
                ax.plot(*piece[m].T, color="0.85", lw=0.6, zorder=0)
        for piece, m in zip(sample.map_hard, sample.map_hard_mask, strict=True):
            if m.sum() > 1:
                ax.plot(*piece[m].T, color="0.45", lw=1.0, zorder=0)
        for a in range(sample.num_agents):
            cur = sample.past[a, -1]
            yaw = float(np.arctan2(cur[3], cur[2]))
            length, width = (float(v) for v in sample.agent_size[a])
            if sample.agent_class[a] == AgentClass.PEDESTRIAN and length <= 0:
                length = width = 0.5
            box = geometry.box_corners(cur[:2].astype(np.float64), yaw, length, width)
            ax.fill(*box.T, color="black" if a == 0 else "0.6", zorder=3, alpha=1.0 if a == 0 else 0.8)
            ax.plot(*past[a][pmask[a]].T, color="tab:blue", lw=1.2, zorder=2)
            if fmask[a].any():
                ax.plot(*fut[a][fmask[a]].T, color="tab:red", lw=1.2, zorder=2)
            track = np.concatenate([cur[None, :2], local[k, 0, a]])
            ax.plot(*track.T, color="darkgreen", lw=1.4, ls="--", zorder=4)
        ax.plot(*intents[k], marker="*", ms=16, color="red" if k == 0 else "green", mec="black", zorder=5)
        prob = s.pred.intent_prob[k]
        title = "most likely intention" if k == 0 else f"intention {k + 1}"
        ax.set_title(f"{title} (p={prob:.2f})" if np.isfinite(prob) else title, fontsize=9)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    fig.suptitle(f"t = {s.pred.stamp - t0:.1f} s into the bag, {sample.num_agents} agents", fontsize=10)
    fig.tight_layout()
    return fig


def draw_figures(scored: Sequence[Scored], out_dir: Path, count: int, t0: float = 0.0) -> list[Path]:
    """What-if figures for ``count`` scored predictions spread evenly over the bag."""
    if not scored or count <= 0:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:  # the project's figure style (pdpp-eval uses it too), when available
        from pdpp_ros.evaluate.figures import draw_whatif
    except ImportError:
        draw_whatif = None
    picks = np.unique(np.linspace(0, len(scored) - 1, min(count, len(scored))).round().astype(int))
    paths = []
    for k in picks:
        s = scored[int(k)]
        path = out_dir / f"whatif_{int(k):03d}.png"
        if draw_whatif is not None:
            sample = figure_sample(s)
            whatif = {
                "intent_xy": geometry.to_local(s.pred.intent_xy, sample.origin)[None],
                "intent_prob": s.pred.intent_prob[None],
                "scenes": geometry.to_local(s.pred.scenes, sample.origin)[None],
                "scene_prob": s.pred.scene_prob[None],
            }
            draw_whatif(sample, whatif, 0, path, intentions=tuple(range(min(4, len(s.pred.intent_xy)))))
        else:
            fig = draw_whatif_panels(s, t0=t0)
            fig.savefig(path, dpi=100)
            plt.close(fig)
        paths.append(path)
    return paths


# ----------------------------------------------------------------------------------------------
# The command


def _data_config(model: Path, config: PipelineConfig) -> DataConfig:
    """The time grid of the model the live node runs (its checkpoint's, else the defaults)."""
    try:
        return Pipeline.load(model, config).data_config
    except Exception:
        return Pipeline(None, config).data_config


def _finish_atomically(staged: list[tuple[Path, Path]]) -> None:
    """Move staged outputs into place (the report's JSON last: it marks a complete report)."""
    for tmp, final in staged:
        if final.exists():
            shutil.rmtree(final) if final.is_dir() else final.unlink()
        tmp.rename(final)


@dataclass
class ReplayResult:
    summary: dict[str, dict[str, float]]
    meta: dict[str, Any]
    report_dir: Path
    out_bag: Path
    figures: list[Path]
    predictions: list[Prediction]


def replay(
    bag: Path,
    out_bag: Path,
    report_dir: Path,
    model: Path,
    realtime: bool = False,
    force: bool = False,
    figures: int = 4,
    rate: float = 1.0,
    node_name: str = NODE_NAME,
    wait_s: float = 30.0,
    drain_s: float = 3.0,
    progress: bool = True,
    markers: bool = True,
) -> ReplayResult:
    """Run a replay (see the module docstring); raises :class:`ReplayError` or ``bags.BagError``."""
    bag, out_bag, report_dir = Path(bag), Path(out_bag), Path(report_dir)
    if out_bag.exists() and not force:
        raise ReplayError(f"{out_bag}: already exists (give --force to replace it)")
    if (report_dir / "report.json").exists() and not force:
        raise ReplayError(f"{report_dir}/report.json: already exists (give --force to replace it)")
    inp = bags.read_input_bag(bag)
    if not inp.ego:
        raise ReplayError(f"{bag}: no ego odometry messages")
    if not inp.maps:
        print(f"pdpp-replay: warning: {bag} has no map; predicting without one", file=sys.stderr)
    config = PipelineConfig(ego_id=inp.ego_id, ego_length=inp.ego_size[0], ego_width=inp.ego_size[1])
    world_frame = inp.world_frame

    gt = GroundTruth.from_input_bag(inp)
    t_start = time.perf_counter()
    if realtime:
        data = _data_config(model, config)
        live = run_live(bag, node_name, rate, wait_s, drain_s, progress)
        preds = live_predictions(live, data.dt)
        snaps, sampler_pipeline = snapshots_at(inp, config, [p.stamp for p in preds])
        pairs = []
        for p in preds:
            snap = snaps.get(round(p.stamp * 1e9))
            if snap is None:
                raise ReplayError(
                    f"the node predicted at {p.stamp:.3f} s, a stamp without ego history in {bag}"
                )
            pairs.append((snap, p))
        messages = live.messages()
        run_s, model_s = time.perf_counter() - t_start, float("nan")
    else:
        try:
            pipeline = Pipeline.load(model, config)
        except Exception as exc:  # CheckpointError and friends, with the file named
            raise ReplayError(f"cannot load the model {model}: {exc}") from exc
        data = pipeline.data_config
        sampler_pipeline = pipeline
        run = run_offline(
            inp, pipeline, progress, world_frame=world_frame, model_name=str(model), markers=markers
        )
        pairs, run_s, model_s, messages = run.pairs, run.wall_s, run.model_s, run.messages
    if not pairs:
        raise ReplayError(f"{bag}: no prediction was made (is the ego history long enough?)")

    t_score = time.perf_counter()
    sampler = getattr(sampler_pipeline, "sample", None)
    scored = [s for s in (score_prediction(p, snap, gt, data, sampler) for snap, p in pairs) if s is not None]
    score_s = time.perf_counter() - t_score
    summary = summarise(scored)
    n = len(pairs)
    meta = {
        "bag": str(bag),
        "mode": "realtime" if realtime else "offline",
        "model": str(model),
        "predictions": n,
        "scored": len(scored),
        "world_frame": world_frame,
        "ego_id": inp.ego_id,
        "ego_size": list(inp.ego_size),
        "run_s": round(run_s, 4),
        "predictions_per_s": round(n / run_s, 3) if run_s > 0 else None,
        "model_share": round(model_s / run_s, 4) if run_s > 0 and math.isfinite(model_s) else None,
        "score_s": round(score_s, 4),
        "intentions_scored": {
            "gt": "Stage 1 token nearest the true ego endpoint",
            "top1": "most likely token",
        },
    }

    # Stage everything under temporary names, then move into place.
    report_dir.mkdir(parents=True, exist_ok=True)
    stage = Path(str(report_dir) + ".partial")
    tmp_bag = out_bag.with_name(out_bag.name + ".partial")
    for p in (stage, tmp_bag):
        if p.exists():
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    try:
        out_bag.parent.mkdir(parents=True, exist_ok=True)
        bags.write_bag(tmp_bag, sorted(messages, key=lambda m: m[1]))
        stage.mkdir(parents=True)
        figs = draw_figures(scored, stage, figures, t0=inp.ego[0][0])
        (stage / "report.md").write_text(format_report(summary, meta), encoding="utf-8")
        report = {b: summary[b] for b in BLOCKS}
        report["meta"] = dict(meta, figures=[f.name for f in figs])
        (stage / "report.json").write_text(json.dumps(report, indent=2, allow_nan=True), encoding="utf-8")
        staged = [(tmp_bag, out_bag)] + [(f, report_dir / f.name) for f in figs]
        staged += [
            (stage / "report.md", report_dir / "report.md"),
            (stage / "report.json", report_dir / "report.json"),
        ]
        _finish_atomically(staged)
    finally:
        for p in (stage, tmp_bag):
            if p.exists():
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink()
    return ReplayResult(
        summary, meta, report_dir, out_bag, [report_dir / f.name for f in figs], [p for _, p in pairs]
    )


def replay_main(argv: list[str]) -> int:
    from pdpp_ros.paths import default_model_path

    p = argparse.ArgumentParser(
        prog="pdpp-replay",
        description="Replay a contract bag through the predictor and score it (CONTRACT.md).",
    )
    p.add_argument("bag", type=Path, help="input bag (rosbag2 folder or .mcap)")
    p.add_argument("--out", required=True, type=Path, help="output bag with /pdpp/output/... topics")
    p.add_argument("--report", required=True, type=Path, help="folder for report.json, report.md, figures")
    p.add_argument("--model", type=Path, help="checkpoint (default: the shipped models/pdpp_sim.pt)")
    p.add_argument("--realtime", action="store_true", help="publish to a running pdpp-predictor instead")
    p.add_argument("--rate", type=float, default=1.0, help="--realtime playback speed factor")
    p.add_argument("--node", default=NODE_NAME, help="--realtime: the node's name (topic namespace)")
    p.add_argument("--wait", type=float, default=30.0, help="--realtime: seconds to wait for the node")
    p.add_argument(
        "--drain", type=float, default=3.0, help="--realtime: seconds of quiet that end the recording"
    )
    p.add_argument("--figures", type=int, default=4, help="what-if figures to draw")
    p.add_argument("--force", action="store_true", help="replace an existing output bag / report")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--no-markers", action="store_true", help="offline: leave the RViz markers out of OUT")
    p.add_argument(
        "--torch-threads", type=int, default=1, help="torch intra-op threads (the node's default: 1)"
    )
    args = p.parse_args(argv)
    if args.torch_threads > 0:
        import torch

        torch.set_num_threads(args.torch_threads)
    model = args.model or default_model_path()
    if not args.realtime and not Path(model).exists():
        print(f"pdpp-replay: no model at {model} (train one or give --model CKPT)", file=sys.stderr)
        return 2
    if args.rate <= 0:
        print("pdpp-replay: --rate must be positive", file=sys.stderr)
        return 2
    try:
        result = replay(
            args.bag,
            args.out,
            args.report,
            Path(model),
            realtime=args.realtime,
            force=args.force,
            figures=args.figures,
            rate=args.rate,
            node_name=args.node,
            wait_s=args.wait,
            drain_s=args.drain,
            progress=not args.quiet,
            markers=not args.no_markers,
        )
    except (ReplayError, bags.BagError) as exc:
        print(f"pdpp-replay: {exc}", file=sys.stderr)
        return 2
    print(format_report(result.summary, result.meta, style="text"))
    m = result.meta
    if m["predictions_per_s"] is not None and m["mode"] == "offline":
        print(
            f"{m['predictions']} predictions in {m['run_s']:.2f} s: {m['predictions_per_s']:.1f} "
            f"predictions/s, {100 * (1 - m['model_share']):.0f}% of the time outside the model"
        )
    print(f"output bag: {result.out_bag}")
    print(f"report: {result.report_dir / 'report.json'}, {result.report_dir / 'report.md'}")
    for f in result.figures:
        print(f"figure: {f}")
    return 0
