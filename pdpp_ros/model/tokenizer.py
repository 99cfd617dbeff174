"""Stage 1 ego intention tokenizer: K_intent learned mode embeddings e_k; per mode
h_k = f_mode([c; e_k]), linear heads give an endpoint token (x, y) and a logit s_k.

The endpoint head regresses an offset from the ego's constant-velocity endpoint (an untrained
tokenizer proposes "keep going"), which shortens training without constraining the tokens."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from pdpp_ros.model.config import EncoderConfig, TokenizerConfig
from pdpp_ros.model.encoder import SceneContext, mlp


def best_first(logits: Tensor) -> tuple[Tensor, Tensor]:
    """(probabilities, order) of ``logits`` over the last dim: the softmax and the indices that
    sort it most likely first (stable: ties keep their original order)."""
    probs = logits.softmax(-1)
    return probs, probs.argsort(dim=-1, descending=True, stable=True)


@dataclass
class IntentTokens:
    """endpoints (B, K, 2) ego-frame metres; logits (B, K). Order is the mode bank's, not sorted."""

    endpoints: Tensor
    logits: Tensor

    def probs(self) -> Tensor:
        return self.logits.softmax(-1)

    def sorted(self) -> tuple[Tensor, Tensor]:
        """(endpoints (B, K, 2), probs (B, K)), most likely first."""
        probs, order = best_first(self.logits)
        return self.endpoints.gather(1, order[..., None].expand(-1, -1, 2)), probs.gather(1, order)

    def nearest(self, target: Tensor) -> Tensor:
        """(B,) index of the token nearest each target endpoint (B, 2): k*, the "GT token"."""
        return (self.endpoints - target[:, None]).norm(dim=-1).argmin(dim=-1)


class IntentTokenizer(nn.Module):
    """:class:`SceneContext` -> :class:`IntentTokens`."""

    def __init__(self, cfg: TokenizerConfig, enc: EncoderConfig, horizon_s: float) -> None:
        super().__init__()
        self.cfg = cfg
        self.horizon_s = horizon_s  # T_f * dt
        self.scale = enc.position_scale_m
        self.mode_embed = nn.Parameter(torch.randn(cfg.num_intents, cfg.mode_embed_dim))
        self.f_mode = mlp([enc.hidden + cfg.mode_embed_dim, cfg.hidden, cfg.hidden], final_activation=True)
        self.endpoint_head = nn.Linear(cfg.hidden, 2)
        self.logit_head = nn.Linear(cfg.hidden, 1)

    def forward(self, ctx: SceneContext) -> IntentTokens:
        b = ctx.context.shape[0]
        k = self.cfg.num_intents
        x = torch.cat([ctx.context[:, None].expand(-1, k, -1), self.mode_embed[None].expand(b, -1, -1)], -1)
        h = self.f_mode(x)
        anchor = ctx.agent_pos[:, 0] + ctx.agent_vel[:, 0] * self.horizon_s  # (B, 2)
        endpoints = anchor[:, None] + self.endpoint_head(h) * self.scale
        return IntentTokens(endpoints=endpoints, logits=self.logit_head(h)[..., 0])
