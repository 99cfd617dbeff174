"""Inference never blocks the inputs: with a model slower than the trigger rate, every input is
still taken at once, pending triggers are replaced (counted) instead of queueing, and the last
prediction is for the newest trigger; a burst of planner queries queues up to the backlog and
every query, answered or refused, gets a result with its own stamp."""

from __future__ import annotations

import numpy as np
import torch
from node_support import Graph, NodeProcess, domain_id, straight_stream

from pdpp_ros.model.config import EncoderConfig, ModelConfig, PredictorConfig
from pdpp_ros.model.pdpp import PDPP
from pdpp_ros.ros import bags, convert
from pdpp_ros.ros.history import EgoState

N_FRAMES = 60


def slow_model(path):
    torch.manual_seed(0)
    # Wide enough that one prediction (~50 ms on one idle core) outlasts several triggers.
    cfg = ModelConfig(
        encoder=EncoderConfig(hidden=256, agent_layers=4),
        predictor=PredictorConfig(hidden=512, interaction_layers=3, token_dim=128, selector_hidden=512),
    )
    return PDPP.from_config(cfg).save(path)


def publish_frame(g: Graph, f):
    """The frame's tracks, then its ego odometry (returned), as a tracker and odometry would."""
    e = f.ego_row
    g.pub_tracks.publish(convert.tracks_to_cloud(f.stamp, "map", bags._frame_rows(f)))
    odo = convert.ego_to_odometry(f.stamp, "map", "base_link", EgoState(*f.xy[e], f.yaw[e], *f.velocity[e]))
    g.pub_ego.publish(odo)
    return odo


def test_slow_model_does_not_block_inputs(tmp_path) -> None:
    model = slow_model(tmp_path / "slow.pt")
    _, frames = straight_stream(seconds=N_FRAMES / 25.0, rate_hz=25.0, agents=12, seed=4)
    dom = domain_id(6)
    params = {"model": str(model), "max_rate_hz": 50.0, "diagnostics_period_s": 0.1}
    with NodeProcess(dom, params, tmp_path / "node.log") as node:
        g = Graph(dom)
        try:
            assert g.wait_for_node(60.0), node.log()
            stamps = []
            for f in frames:
                odo = publish_frame(g, f)
                stamps.append(convert.to_nsec(odo.header.stamp))
                g.spin_for(0.04)  # 25 Hz wall clock, the stamps' rate: faster than the model
            # All inputs are taken promptly although predictions are still running.
            assert g.spin_until(
                lambda: (
                    int(g.last_status()[1].get("received_ego", 0)) == len(frames)
                    and int(g.last_status()[1].get("received_tracks", 0)) == len(frames)
                ),
                3.0,
            ), {k: v for k, v in g.last_status()[1].items() if k.startswith(("received", "pred", "trig"))}
            _, values = g.last_status()
            assert int(values["predictions"]) < len(frames) - 10, values  # they did not keep up
            # Settle: the newest trigger is the one predicted last; nothing queued behind it.
            g.spin_until(
                lambda: (
                    g.received["whatif"]
                    and convert.to_nsec(g.received["whatif"][-1].header.stamp) == stamps[-1]
                ),
                20.0,
            )
            g.spin_for(0.5)
            _, values = g.last_status()
            assert convert.to_nsec(g.received["whatif"][-1].header.stamp) == stamps[-1]
            triggered = len(frames) - 10  # every odometry once the ego has 0.4 s of history
            replaced, predicted = int(values["triggers_replaced"]), int(values["predictions"])
            assert replaced > 0 and predicted == len(g.received["whatif"])
            assert replaced + predicted == triggered, values
            got = [convert.to_nsec(m.header.stamp) for m in g.received["whatif"]]
            assert (np.diff(got) > 0).all() and set(got) <= set(stamps)
            assert node.alive()
        finally:
            g.close()


def test_query_burst_queues_up_to_the_backlog_and_answers_every_query(tmp_path) -> None:
    model = slow_model(tmp_path / "slow.pt")
    _, frames = straight_stream(seconds=1.2, rate_hz=25.0, agents=8, seed=5)
    dom = domain_id(7)
    params = {"model": str(model), "max_rate_hz": 0.05, "diagnostics_period_s": 0.1}
    with NodeProcess(dom, params, tmp_path / "node.log") as node:
        g = Graph(dom)
        try:
            assert g.wait_for_node(60.0), node.log()
            for f in frames:  # history for the queries; at most one triggered prediction
                publish_frame(g, f)
                g.spin_for(0.01)
            g.spin_for(0.5)
            ego = frames[-1].xy[frames[-1].ego_row]
            burst = 25  # far more than QUERY_BACKLOG, far faster than the model answers
            for k in range(burst):
                q = convert.endpoints_to_poses(float(1000 + k), "map", ego + np.array([[5.0 + k, 0.0]]))
                g.pub_query.publish(q)
                g.spin_for(0.005)  # within the topic's keep-last-10 QoS: DDS drops none

            def settled() -> bool:  # a result for every query the node took (a starved CPU may
                # let DDS overwrite a few in the node's keep-last-10 reader: those never arrive)
                status = g.last_status()
                taken = int(status[1].get("received_queries", -1)) if status else -1
                return taken == len(g.received["query_result"]) > 0

            g.spin_for(0.5)
            assert g.spin_until(settled, 30.0), (len(g.received["query_result"]), g.last_status())
            g.spin_for(0.3)
            _, values = g.last_status()
            results = {m.header.stamp.sec: m.width for m in g.received["query_result"]}
            assert len(results) == len(g.received["query_result"]) >= burst - 5, values
            assert set(results) <= set(range(1000, 1000 + burst))  # each with its own query's stamp
            answered = [s for s, w in results.items() if w > 0]
            refused = [s for s, w in results.items() if w == 0]
            assert refused and len(answered) >= 10  # the backlog's worth, at least, was answered
            assert int(values["query_backlog_full"]) == len(refused), values
            assert int(values["queries"]) == len(answered), values
            assert node.alive()
        finally:
            g.close()
