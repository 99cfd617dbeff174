"""Beam search over per-agent marginals: joint scene candidates from the top-R modes of each agent.

A joint candidate picks one marginal mode per agent; its score is the sum of the chosen modes'
log-probabilities. Because that score is a sum of independent per-agent terms, keeping the
best ``num_beams`` partial scenes after each agent is exact: the result is the ``num_beams``
best combinations of the top-R modes, whatever the order the agents are visited in (so
permuting agents permutes the choices and leaves the scores unchanged, ties aside).
"""

from __future__ import annotations

import torch
from torch import Tensor


def beam_search(log_probs: Tensor, agent_mask: Tensor, top_r: int, num_beams: int) -> tuple[Tensor, Tensor]:
    """Best ``num_beams`` joint mode choices.

    log_probs (B, N, M): per-agent mode log-probabilities; agent_mask (B, N) real agents.
    Returns ``modes`` (B, S, N) long (padded agents get mode 0) and ``scores`` (B, S), sorted
    best first, S = num_beams. Candidates are pairwise distinct; when fewer than ``num_beams``
    distinct combinations exist (few agents, small R) the missing ones repeat the best
    candidate with score ``-inf`` so callers can mask them (their probability becomes 0).
    """
    if log_probs.dim() != 3:
        raise ValueError(f"beam_search: log_probs must be (B, N, M), got {tuple(log_probs.shape)}")
    b, n, m = log_probs.shape
    r = max(1, min(top_r, m))
    top_lp, top_idx = log_probs.topk(r, dim=-1)  # (B, N, R), best first
    # A padded agent has a single free choice (mode 0, score 0) so it never multiplies the beams.
    pad_lp = torch.full_like(top_lp, float("-inf"))
    pad_lp[..., 0] = 0.0
    top_lp = torch.where(agent_mask[..., None], top_lp, pad_lp)
    top_idx = torch.where(agent_mask[..., None], top_idx, torch.zeros_like(top_idx))

    neg_inf = float("-inf")
    scores = torch.full((b, num_beams), neg_inf, dtype=log_probs.dtype, device=log_probs.device)
    scores[:, 0] = 0.0  # one empty partial scene to start from
    modes = torch.zeros(b, num_beams, n, dtype=torch.long, device=log_probs.device)
    for i in range(n):
        cand = scores[:, :, None] + top_lp[:, i, None, :]  # (B, S, R)
        flat = cand.reshape(b, -1)
        best, pos = flat.topk(num_beams, dim=-1)  # sorted, best first
        parent = torch.div(pos, r, rounding_mode="floor")
        choice = pos % r
        modes = modes.gather(1, parent[..., None].expand(-1, -1, n)).clone()
        modes[:, :, i] = top_idx[:, i].gather(1, choice)
        scores = best
    # Invalid (-inf) slots: point them at the best candidate so their trajectories stay sensible.
    invalid = ~torch.isfinite(scores)
    modes = torch.where(invalid[..., None], modes[:, :1].expand_as(modes), modes)
    return modes, scores
