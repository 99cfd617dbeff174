"""Figures: a simulated sample, and the what-if panels from a real model's ``WhatIf``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pdpp_ros.evaluate.figures import draw_sample, draw_whatif
from pdpp_ros.schema import WhatIf, collate
from pdpp_ros.sim import generate_samples


@pytest.fixture(scope="module")
def samples():
    return list(generate_samples(4, seed=12, counterfactuals=3))


def _image(path):
    import matplotlib.image

    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 300
    return img


def test_draw_sample_writes_a_readable_png(tmp_path, samples):
    out = draw_sample(samples[0], tmp_path / "sub" / "sample.png")
    assert out.exists() and out.stat().st_size > 20_000
    img = _image(out)
    # Not blank: map lines, agents and trajectories in several colours.
    colours = np.unique((img[..., :3] * 8).astype(int).reshape(-1, 3), axis=0)
    assert len(colours) > 20


def test_draw_whatif_from_a_real_model(tmp_path, samples):
    from pdpp_ros.model.pdpp import PDPP

    torch.manual_seed(0)
    model = PDPP.from_config().eval()
    batch = collate(samples)
    with torch.no_grad():
        whatif = model.predict(batch)
    out = draw_whatif(samples[1], whatif.numpy(), 1, tmp_path / "whatif.png")
    img = _image(out)
    assert img.shape[1] > 2.5 * img.shape[0]  # four panels side by side


def test_draw_whatif_of_the_simulators_counterfactual_truth(tmp_path, samples):
    """The simulator's own counterfactual futures as a what-if: factual goal + K alternatives."""
    s = samples[2]
    k = s.cf_goals.shape[0]
    intent = np.concatenate([s.ego_endpoint[None], s.cf_goals])[None]  # (1, I, 2)
    scenes = np.concatenate([s.future[None, :, :, :2], s.cf_future[..., :2]])[
        None, :, None
    ]  # (1, I, 1, N, T, 2)
    whatif = WhatIf(
        intent_xy=torch.from_numpy(intent),
        intent_prob=torch.full((1, k + 1), 1.0 / (k + 1)),
        scenes=torch.from_numpy(np.ascontiguousarray(scenes)),
        scene_prob=torch.ones(1, k + 1, 1),
        agent_mask=torch.ones(1, s.num_agents, dtype=torch.bool),
    )
    out = draw_whatif(s, whatif.numpy(), 0, tmp_path / "truth.png", intentions=range(k + 1))
    _image(out)


def test_draw_whatif_rejects_bad_input(tmp_path, samples):
    with pytest.raises(ValueError, match="intent_xy"):
        draw_whatif(samples[0], {"scenes": np.zeros(1)}, 0, tmp_path / "x.png")
    good = {
        "intent_xy": np.zeros((1, 2, 2)),
        "scenes": np.zeros((1, 2, 1, samples[0].num_agents, 10, 2)),
        "scene_prob": np.ones((1, 2, 1)),
    }
    with pytest.raises(ValueError, match="none of the intentions"):
        draw_whatif(samples[0], good, 0, tmp_path / "x.png", intentions=(5, 6))
