"""Inference never blocks the inputs: with a model slower than the trigger rate, every input is
still taken at once, pending triggers are replaced (counted) instead of queueing, and the last
prediction is for the newest trigger."""

from __future__ import annotations

import numpy as np
import torch
from test_node_helpers import Graph, NodeProcess, domain_id, straight_stream

from pdpp_ros.model.config import EncoderConfig, ModelConfig, PredictorConfig
from pdpp_ros.model.pdpp import PDPP
from pdpp_ros.ros import bags, convert
from pdpp_ros.ros.history import EgoState

N_FRAMES = 60


def test_slow_model_does_not_block_inputs(tmp_path) -> None:
    torch.manual_seed(0)
    # Wide enough that one prediction (~50 ms on one idle core) outlasts several triggers.
    cfg = ModelConfig(
        encoder=EncoderConfig(hidden=256, agent_layers=4),
        predictor=PredictorConfig(hidden=512, interaction_layers=3, token_dim=128, selector_hidden=512),
    )
    model = PDPP.from_config(cfg).save(tmp_path / "slow.pt")
    _, frames = straight_stream(seconds=N_FRAMES / 25.0, rate_hz=25.0, agents=12, seed=4)
    dom = domain_id(6)
    params = {"model": str(model), "max_rate_hz": 50.0, "diagnostics_period_s": 0.1}
    with NodeProcess(dom, params, tmp_path / "node.log") as node:
        g = Graph(dom)
        try:
            assert g.wait_for_node(60.0), node.log()
            stamps = []
            for f in frames:
                e = f.ego_row
                g.pub_tracks.publish(convert.tracks_to_cloud(f.stamp, "map", bags._frame_rows(f)))
                odo = convert.ego_to_odometry(
                    f.stamp, "map", "base_link", EgoState(*f.xy[e], f.yaw[e], *f.velocity[e])
                )
                g.pub_ego.publish(odo)
                stamps.append(convert.to_nsec(odo.header.stamp))
                g.spin_for(0.012)  # ~80 Hz wall clock (stamps 0.04 s apart): far faster than the model
            # All inputs are taken promptly although predictions are still running.
            assert g.spin_until(
                lambda: (
                    int(g.last_status()[1].get("received_ego", 0)) == len(frames)
                    and int(g.last_status()[1].get("received_tracks", 0)) == len(frames)
                ),
                3.0,
            ), {k: v for k, v in g.last_status()[1].items() if k.startswith(("received", "pred", "trig"))}
            _, values = g.last_status()
            assert int(values["predictions"]) < len(frames) // 2, values  # they did not keep up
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
