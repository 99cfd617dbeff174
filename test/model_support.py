"""Helpers of the model, evaluation and baseline tests (a helper module, no tests): a tiny
randomly initialised model and synthetic samples built the real way (tracks -> build_sample)."""

from __future__ import annotations

import numpy as np
import torch

from pdpp_ros.model.config import EncoderConfig, ModelConfig, PredictorConfig, TokenizerConfig
from pdpp_ros.model.pdpp import PDPP
from pdpp_ros.schema import AgentTracks, DataConfig, MapPolylines, Sample, build_sample


def tiny_model(seed: int = 0, **predictor: object) -> PDPP:
    """A PDPP small enough to run a forward pass in milliseconds (random weights);
    ``predictor``: other PredictorConfig values (e.g. ``shared_candidates=True``)."""
    torch.manual_seed(seed)
    return PDPP.from_config(
        ModelConfig(
            encoder=EncoderConfig(hidden=16, agent_layers=1, map_layers=1, heads=2),
            tokenizer=TokenizerConfig(mode_embed_dim=8, hidden=16),
            predictor=PredictorConfig(
                token_dim=16, hidden=16, mode_feature_dim=8, selector_hidden=16, **predictor
            ),
        )
    )


def synthetic_samples(n: int, seed: int = 0, config: DataConfig | None = None) -> list[Sample]:
    """Samples from simple synthetic tracks (constant turn rate and speed) on a corridor map."""
    cfg = config or DataConfig()
    rng = np.random.default_rng(seed)
    steps = cfg.past_steps + cfg.future_steps
    out = []
    for _ in range(n):
        na = int(rng.integers(2, 8))
        t = np.arange(steps) * cfg.dt
        yaw = rng.uniform(-np.pi, np.pi, na)[:, None] + rng.uniform(-0.15, 0.15, na)[:, None] * t
        speed = rng.uniform(0.0, 3.0, na)[:, None] + rng.uniform(-0.3, 0.3, na)[:, None] * t
        vel = np.clip(speed, 0, None)[..., None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
        xy = rng.uniform(-15, 15, (na, 2))[:, None] + np.cumsum(vel * cfg.dt, axis=1)
        classes = rng.integers(0, 5, na)
        tracks = AgentTracks(
            ids=np.arange(na),
            classes=classes,
            sizes=np.where(classes[:, None] == 3, [0.5, 0.5], [4.5, 1.9]),
            xy=xy,
            yaw=yaw,
            velocity=vel,
            mask=np.ones((na, steps), bool),
            current=cfg.past_steps - 1,
        )
        world_map = MapPolylines(
            soft=[np.array([[-30.0, -6.0], [30.0, -6.0]]), np.array([[-30.0, 6.0], [30.0, 6.0]])],
            hard=[np.array([[-30.0, 9.0], [30.0, 9.0]]), np.array([[5.0, -12.0], [9.0, -12.0], [9.0, -9.0]])],
        )
        out.append(build_sample(tracks, 0, world_map, cfg))
    return out
