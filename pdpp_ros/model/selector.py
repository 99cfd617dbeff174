"""Learned scene selector: scores each joint candidate from the (token-conditioned) global context
and the sum of its chosen per-agent mode features; a softmax gives the scene probabilities."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from pdpp_ros.model.encoder import mlp


class SceneSelector(nn.Module):
    """Summed candidate features (B, I, S, F), global context (B, I, G), beam scores (B, I, S)
    -> selector logits (B, I, S)."""

    def __init__(self, feature_dim: int, global_dim: int, hidden: int) -> None:
        super().__init__()
        self.net = mlp([feature_dim + global_dim + 1, hidden, hidden, 1])

    def forward(self, summed_features: Tensor, global_context: Tensor, beam_scores: Tensor) -> Tensor:
        s = summed_features.shape[-2]
        valid = torch.isfinite(beam_scores)
        # the beam score enters relative to the best candidate, finite and scale-free
        rel = torch.where(valid, beam_scores - beam_scores[..., :1], torch.zeros_like(beam_scores))
        x = torch.cat(
            [
                summed_features,
                global_context[..., None, :].expand(*summed_features.shape[:-2], s, -1),
                rel[..., None],
            ],
            dim=-1,
        )
        logits = self.net(x)[..., 0]
        return logits.masked_fill(~valid, float("-inf"))
