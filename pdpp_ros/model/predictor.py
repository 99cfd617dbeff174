"""Stage 2 conditional joint predictor (the paper's Sec. "Conditional Joint Prediction").

For ``I`` ego intentions per sample, all decoded in one pass:
token MLP tau_k -> FiLM on each agent's context h_i -> exposure gate e_i (geometry of agent i
against the ego-to-token segment l_k) applied by a small gating network -> a Transformer layer
over the conditioned agents of each intention (and ``adapter_layers`` residual blocks, which a
trained predictor can gain as the identity) -> M marginal futures per agent, each with a logit
and a compact per-mode feature -> beam search over the top-R marginals -> K_scene joint
candidates -> the scene selector's probabilities (-> with ``reaction_head``, a correction of each
non-ego agent's future under each intention, added to all its marginals after the ranking).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from pdpp_ros.model.beam import beam_search
from pdpp_ros.model.config import EncoderConfig, PredictorConfig
from pdpp_ros.model.encoder import SceneContext, mlp
from pdpp_ros.model.selector import SceneSelector
from pdpp_ros.model.tokenizer import best_first


@dataclass
class JointPrediction:
    """Stage 2 output for ``I`` intentions per sample (``S`` = K_scene, ``M`` marginals, ``T`` = T_f).

    marginals (B, I, N, M, T, 2) ego-frame positions; marginal_logits (B, I, N, M);
    mode_features (B, I, N, M, F); exposure (B, I, N) the gate values e_i;
    scene_modes (B, I, S, N) long: the marginal chosen for each agent in each candidate;
    beam_scores (B, I, S): summed log-probabilities (``-inf`` for missing candidates);
    scene_logits (B, I, S): selector logits (``-inf`` for missing candidates), candidates in
    beam order; scenes (B, I, S, N, T, 2) the candidates' trajectories; agent_mask (B, N).
    """

    marginals: Tensor
    marginal_logits: Tensor
    mode_features: Tensor
    exposure: Tensor
    scene_modes: Tensor
    beam_scores: Tensor
    scene_logits: Tensor
    scenes: Tensor
    agent_mask: Tensor

    def ranked(self) -> tuple[Tensor, Tensor]:
        """(scenes (B, I, S, N, T, 2), probs (B, I, S)) sorted by selector probability, best first."""
        probs, order = best_first(self.scene_logits)
        return pick_rows(self.scenes, order, 2), probs.gather(2, order)

    def scene_probs(self) -> Tensor:
        return self.scene_logits.softmax(-1)

    def top_scene(self) -> Tensor:
        """(B, I, N, T, 2): the most likely candidate under each intention (the first of
        :meth:`ranked`), without gradient."""
        b, i, _, n, t = self.scenes.shape[:5]
        top = self.scene_logits.detach().argmax(-1)  # (B, I)
        index = top[:, :, None, None, None, None].expand(b, i, 1, n, t, 2)
        return self.scenes.detach().gather(2, index)[:, :, 0]


def pick_rows(values: Tensor, index: Tensor, dim: int) -> Tensor:
    """``values`` (*L, K, *R) indexed along ``dim`` (= len(L)) by ``index`` (*L, *J): out[l, j]
    = values[l, index[l, j]], shape (*L, *J, *R). The same as ``gather`` with the index expanded
    over ``R``, as one ``index_select`` of flat rows: the graph backend then copies only the
    rows it picks instead of materialising the expanded index (the costliest gathers of the
    exported graph before)."""
    lead, k = values.shape[:dim], values.shape[dim]
    rest = values.shape[dim + 1 :]
    n_lead = 1
    for size in lead:
        n_lead *= size
    offset = torch.arange(n_lead, device=index.device).reshape(*lead, *([1] * (index.dim() - dim))) * k
    flat = values.reshape(n_lead * k, -1).index_select(0, (index + offset).reshape(-1))
    return flat.reshape(*index.shape, *rest)


def segment_distance(points: Tensor, seg_a: Tensor, seg_b: Tensor) -> Tensor:
    """Distance of points (..., 2) to segments seg_a -> seg_b (broadcastable (..., 2)); shape (...)."""
    ab = seg_b - seg_a
    ap = points - seg_a
    denom = (ab * ab).sum(-1).clamp(min=1e-9)
    t = ((ap * ab).sum(-1) / denom).clamp(0.0, 1.0)
    closest = seg_a + t[..., None] * ab
    return (points - closest).norm(dim=-1)


CONFLICT_FEATURES = 4


def conflict_features(
    pos: Tensor, vel: Tensor, intents: Tensor, steps: int, dt: float, length_m: float
) -> Tensor:
    """How the ego's path to each token meets each agent's constant-velocity path.

    pos, vel (B, N, 2) ego-frame positions and velocities (agent 0 is the ego), intents (B, I, 2)
    the tokens' 4 s endpoints. The ego is taken to move uniformly along the straight line to the
    token, the agent at its current velocity, both at the ``steps + 1`` times 0, dt, ... The
    result (B, I, N, 4) is: exp(-gap/length) of the closest same-time gap and that time as a
    fraction of the horizon (would they meet if nobody reacts, and when); exp(-gap/length) of
    the closest gap between the two paths at any times, and (t_ego - t_agent) / horizon at it
    (do the paths cross, and who gets there first). No gradient: inputs are geometry only.
    """
    pos, intents = pos.detach(), intents.detach()
    frac = torch.arange(steps + 1, device=pos.device, dtype=pos.dtype) / steps  # (T+1,)
    ego0 = pos[:, 0]  # (B, 2)
    ego = ego0[:, None, None] + (intents - ego0[:, None])[:, :, None] * frac[:, None]  # (B, I, T+1, 2)
    return path_conflict_features(pos, vel, ego, dt, length_m)


def path_conflict_features(pos: Tensor, vel: Tensor, ego_path: Tensor, dt: float, length_m: float) -> Tensor:
    """:func:`conflict_features` for any ego path: ``ego_path`` (B, I, T+1, 2) the ego's
    positions at times 0, dt, ..., T dt under each intention (e.g. its predicted future,
    ``PredictorConfig.adapter_ego_path``), each agent on its constant-velocity path. (B, I, N, 4)."""
    pos, vel = pos.detach(), vel.detach()
    times = torch.arange(ego_path.shape[2], device=pos.device, dtype=pos.dtype) * dt
    agent = pos[:, :, None] + vel[:, :, None] * times[:, None]  # (B, N, T+1, 2)
    return paths_conflict_features(ego_path, agent[:, None], length_m)


def paths_conflict_features(ego_path: Tensor, agent_paths: Tensor, length_m: float) -> Tensor:
    """The four conflict features of :func:`conflict_features` between two given paths: the
    ego's ``ego_path`` (B, I, T+1, 2) and each agent's ``agent_paths`` (B, I or 1, N, T+1, 2),
    both at the times 0, dt, ..., T dt. (B, I, N, 4); no gradient."""
    ego, agent = ego_path.detach(), agent_paths.detach()
    n_t = ego.shape[2]
    steps = n_t - 1
    same = (ego[:, :, None] - agent).norm(dim=-1)  # (B, I, N, T+1)
    gap_same, t_same = same.min(-1)
    cross = (ego[:, :, None, :, None] - agent[:, :, :, None]).norm(dim=-1)  # (B, I, N, T_ego, T_agent)
    gap_path, flat = cross.flatten(-2).min(-1)
    t_ego = torch.div(flat, n_t, rounding_mode="floor")
    t_agent = flat - t_ego * n_t
    return torch.stack(
        [
            torch.exp(-gap_same / length_m),
            t_same.to(ego.dtype) / steps,
            torch.exp(-gap_path / length_m),
            (t_ego - t_agent).to(ego.dtype) / steps,
        ],
        -1,
    )


AGENT_PATH_TIMES = 4  # quarters of the horizon at which the ego's offset from an agent is given
AGENT_PATH_FEATURES = CONFLICT_FEATURES + 2 * AGENT_PATH_TIMES


def agent_path_features(
    ego_path: Tensor, agent_paths: Tensor, heading: Tensor, length_m: float, scale_m: float
) -> Tensor:
    """How the ego's path meets each agent's own path (``PredictorConfig.adapter_agent_paths``).

    ego_path (B, I, T+1, 2) and agent_paths (B, I, N, T+1, 2) positions at 0, dt, ..., T dt,
    heading (B, N, 2) each agent's current (cos, sin). (B, I, N, 12): the four
    :func:`paths_conflict_features` of the two paths, then the ego's offset from the agent at
    T/4, T/2, 3T/4 and T (the whole steps at or before them), in the agent's current heading
    frame, over ``scale_m`` (gaps enter the conflict features as exp(-gap / length_m)). No gradient.
    """
    ego, agent = ego_path.detach(), agent_paths.detach()
    steps = ego.shape[2] - 1
    at = [steps * (j + 1) // AGENT_PATH_TIMES for j in range(AGENT_PATH_TIMES)]  # (whole steps)
    offset = ego[:, :, None, at] - agent[:, :, :, at]  # (B, I, N, 4, 2)
    cos, sin = heading[..., 0][:, None, :, None], heading[..., 1][:, None, :, None]  # (B, 1, N, 1)
    local = torch.stack(
        [cos * offset[..., 0] + sin * offset[..., 1], -sin * offset[..., 0] + cos * offset[..., 1]], -1
    )
    b, i, n = local.shape[:3]
    conflict = paths_conflict_features(ego, agent, length_m)
    return torch.cat([conflict, local.reshape(b, i, n, -1) / scale_m], -1)


def reaction_features(
    x: Tensor,
    pos: Tensor,
    vel: Tensor,
    heading: Tensor,
    top_scene: Tensor,
    dt: float,
    length_m: float,
    scale_m: float,
) -> Tensor:
    """The inputs of the reaction head (``PredictorConfig.reaction_head``) per intention and agent.

    x (B, I, N, H) the conditioned agent features; pos, vel (B, N, 2) and heading (B, N, 2)
    (cos, sin) the agents' current state, ego frame; top_scene (B, I, N, T, 2) every agent's
    future in the most likely scene under each intention. (B, I, N, H + 4T + 8): x, then the
    ego's and the agent's own future relative to the agent's current position in its heading
    frame over ``scale_m`` (2T each), then the conflict features of the ego's future against
    the agent's constant-velocity path and against its own future (4 each). Only x carries a
    gradient: the rest is geometry of a prediction already made.
    """
    top = top_scene.detach()
    b, i, n, t = top.shape[:4]
    cos, sin = heading[..., 0][:, None, :, None], heading[..., 1][:, None, :, None]  # (B, 1, N, 1)

    def local(points: Tensor) -> Tensor:  # (B, I, N, T, 2) ego frame -> agent frame over scale
        rel = points - pos.detach()[:, None, :, None]
        return torch.stack(
            [cos * rel[..., 0] + sin * rel[..., 1], -sin * rel[..., 0] + cos * rel[..., 1]], -1
        )

    ego_future = top[:, :, :1].expand(b, i, n, t, 2)
    start = pos.detach()[:, None, :, None].expand(b, i, n, 1, 2)
    paths = torch.cat([start, top], dim=3)  # (B, I, N, T+1, 2)
    ego_path = paths[:, :, 0]
    return torch.cat(
        [
            x,
            local(ego_future).reshape(b, i, n, 2 * t) / scale_m,
            local(top).reshape(b, i, n, 2 * t) / scale_m,
            path_conflict_features(pos, vel, ego_path, dt, length_m),
            paths_conflict_features(ego_path, paths, length_m),
        ],
        -1,
    )


class ReactionHead(nn.Module):
    """:func:`reaction_features` -> a correction (B, I, N, T, 2) of each non-ego agent's future
    under each intention, ego frame metres (zero for the ego and absent agents). An MLP whose
    output layer starts at zero, so a trained predictor gains the head without changing what it
    predicts; the output is per-step offsets in the agent's heading frame, in ``scale_m`` units.
    With ``heads`` > 1 it is the mean of that many such MLPs (``PredictorConfig.reaction_heads``)."""

    def __init__(self, in_dim: int, hidden: int, future_steps: int, scale_m: float, heads: int = 1) -> None:
        super().__init__()
        self.future_steps = future_steps
        self.scale = scale_m
        self.heads = heads
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 2 * future_steps),
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        if heads > 1:  # the other heads' layers, stacked: (heads - 1, in, out) and (heads - 1, out),
            # initialised as nn.Linear does (uniform in +-1/sqrt(fan_in)) with zero output layers
            def stacked(fan_in: int, *shape: int, zero: bool = False) -> nn.Parameter:
                bound = 0.0 if zero else 1.0 / math.sqrt(fan_in)
                return nn.Parameter(torch.empty(heads - 1, *shape).uniform_(-bound, bound))

            self.more = nn.ParameterList(
                [
                    stacked(in_dim, in_dim, hidden),
                    stacked(in_dim, hidden),
                    stacked(hidden, hidden, hidden),
                    stacked(hidden, hidden),
                    stacked(hidden, hidden, 2 * future_steps, zero=True),
                    stacked(hidden, 2 * future_steps, zero=True),
                ]
            )

    def _raw(self, features: Tensor) -> Tensor:
        """The mean of the heads' outputs (..., 2T) in ``scale_m`` units, agent frame."""
        out = self.net(features)
        if self.heads == 1:
            return out
        w0, b0, w1, b1, w2, b2 = self.more
        flat = features.reshape(1, -1, features.shape[-1])  # (1, rows, F) against (H-1, F, hidden)
        h = torch.relu(torch.matmul(flat, w0) + b0[:, None])
        h = torch.relu(torch.matmul(h, w1) + b1[:, None])
        others = (torch.matmul(h, w2) + b2[:, None]).sum(0)  # (rows, 2T)
        return (out + others.reshape(out.shape)) / self.heads

    def agent_offsets(self, features: Tensor, heading: Tensor) -> Tensor:
        """features (..., F) of agents with headings (..., 2) (broadcast against the features'
        leading dimensions) -> their offsets (..., T, 2) in the ego frame, no masking. The head
        is the same function for every agent, so training can feed it agents, not scenes."""
        out = self._raw(features).unflatten(-1, (self.future_steps, 2)) * self.scale
        cos, sin = heading[..., 0, None], heading[..., 1, None]
        return torch.stack([cos * out[..., 0] - sin * out[..., 1], sin * out[..., 0] + cos * out[..., 1]], -1)

    def forward(self, features: Tensor, heading: Tensor, mask: Tensor) -> Tensor:
        """features (B, I, N, F), heading (B, N, 2), mask (B, N) -> (B, I, N, T, 2)."""
        world = self.agent_offsets(features, heading[:, None])
        keep = mask.clone()
        keep[:, 0] = False  # the ego's future is what the token says, not a reaction
        return world * keep[:, None, :, None, None].to(world.dtype)


def diverse_candidates(
    log_probs: Tensor,
    endpoints: Tensor,
    agent_mask: Tensor,
    beam_modes: Tensor,
    beam_scores: Tensor,
    margin: float,
    min_dist_m: float,
) -> tuple[Tensor, Tensor]:
    """Joint candidates that differ in many agents at once (``PredictorConfig.candidates = "diverse"``).

    log_probs (B, N, M), endpoints (B, N, M, 2) of the marginals, agent_mask (B, N), and the
    beam's ``beam_modes`` (B, S, N) / ``beam_scores`` (B, S). Scene 0 is the top combination.
    Scene s switches every real agent whose best mode *new to it* (ending more than
    ``min_dist_m`` from the endpoints of the modes it took in scenes < s) is within ``margin``
    nats of its best mode, the others keep their best mode. Scenes equal to an earlier one are
    dropped and the beam's candidates fill the freed places (in their order), so the result has
    S pairwise distinct candidates where the beam has them. Scores are summed log-probabilities
    (``-inf`` for missing candidates). A loop over the S scenes only; no gradient.
    """
    b, n, m = log_probs.shape
    s = beam_modes.shape[1]
    mask = agent_mask
    top_lp, top = log_probs.max(-1)  # (B, N)
    near = (endpoints[:, :, :, None] - endpoints[:, :, None]).norm(dim=-1) < min_dist_m  # (B, N, M, M)
    used = nn.functional.one_hot(top, m).bool()  # (B, N, M)
    scenes = [top]
    for _ in range(1, s):
        novel = ~(near & used[:, :, None]).any(-1)  # (B, N, M): far from every used mode
        lp = log_probs.masked_fill(~novel, float("-inf"))
        alt_lp, alt = lp.max(-1)
        switch = mask & (alt_lp >= top_lp - margin)
        scenes.append(torch.where(switch, alt, top))
        used = used | (nn.functional.one_hot(alt, m).bool() & switch[..., None])
    div = torch.stack(scenes, 1)  # (B, S, N)
    div = torch.where(mask[:, None], div, torch.zeros_like(div))
    div_scores = torch.where(
        mask[:, None], log_probs.gather(2, div.transpose(1, 2)).transpose(1, 2), 0.0
    ).sum(-1)
    cand = torch.cat([div, beam_modes], 1)  # (B, 2S, N)
    scores = torch.cat([div_scores, beam_scores], 1)
    same = (cand[:, :, None] == cand[:, None]).all(-1)  # (B, 2S, 2S)
    earlier = torch.ones(2 * s, 2 * s, dtype=torch.bool, device=cand.device).tril(-1)
    keep = ~(same & earlier).any(-1) & torch.isfinite(scores)  # (B, 2S)
    pos = torch.arange(2 * s, device=cand.device)
    order = torch.where(keep, pos, pos + 2 * s).argsort(-1)[:, :s]  # kept ones first, in order
    modes = cand.gather(1, order[..., None].expand(b, s, n))
    out = scores.gather(1, order).masked_fill(~keep.gather(1, order), float("-inf"))
    invalid = ~torch.isfinite(out)
    modes = torch.where(invalid[..., None], modes[:, :1].expand_as(modes), modes)
    return modes, out


class ExposureGate(nn.Module):
    """e_i = sigma(alpha [R_path - d_line(p_i, l_k)]_+ + beta [R_end - |p_i - g_k|]_+), then a small
    gating network turns e_i into a per-channel gate on the agent's conditioned feature.

    alpha, beta, R_path, R_end are learnable scalars (kept positive through softplus).
    """

    def __init__(self, cfg: PredictorConfig, feature_dim: int) -> None:
        super().__init__()

        def inv_softplus(x: float) -> Tensor:
            return torch.log(torch.expm1(torch.tensor(float(x))))

        self.raw_alpha = nn.Parameter(inv_softplus(cfg.gate_alpha))
        self.raw_beta = nn.Parameter(inv_softplus(cfg.gate_beta))
        self.raw_r_path = nn.Parameter(inv_softplus(cfg.gate_r_path_m))
        self.raw_r_end = nn.Parameter(inv_softplus(cfg.gate_r_end_m))
        self.gate_net = nn.Sequential(nn.Linear(feature_dim + 1, feature_dim), nn.Sigmoid())

    def exposure(self, agent_pos: Tensor, ego_pos: Tensor, intents: Tensor) -> Tensor:
        """agent_pos (B, N, 2), ego_pos (B, 2), intents (B, I, 2) -> e (B, I, N) in [0.5, 1]."""
        f = nn.functional.softplus
        p = agent_pos[:, None]  # (B, 1, N, 2)
        start = ego_pos[:, None, None]  # (B, 1, 1, 2)
        goal = intents[:, :, None]  # (B, I, 1, 2)
        d_line = segment_distance(p, start, goal)
        d_end = (p - goal).norm(dim=-1)
        z = f(self.raw_alpha) * torch.relu(f(self.raw_r_path) - d_line) + f(self.raw_beta) * torch.relu(
            f(self.raw_r_end) - d_end
        )
        return torch.sigmoid(z)

    def forward(self, features: Tensor, exposure: Tensor) -> Tensor:
        """features (B, I, N, F), exposure (B, I, N) -> gated features (B, I, N, F)."""
        return features * self.gate_net(torch.cat([features, exposure[..., None]], dim=-1))


class AdapterBlock(nn.Module):
    """A pre-norm residual block over the conditioned agents of each intention: x + attn(LN x),
    then x + MLP([LN x; token geometry]). Both output projections start at zero, so a new block
    is exactly the identity and a trained predictor gains it without changing what it predicts
    (``PredictorConfig.adapter_layers``)."""

    def __init__(self, hidden: int, geo_dim: int, mlp_hidden: int, heads: int = 4) -> None:
        super().__init__()
        self.norm_attn = nn.LayerNorm(hidden)
        self.attn = nn.MultiheadAttention(hidden, heads, batch_first=True)
        self.norm_mlp = nn.LayerNorm(hidden)
        self.mlp = nn.Sequential(
            nn.Linear(hidden + geo_dim, mlp_hidden), nn.ReLU(), nn.Linear(mlp_hidden, hidden)
        )
        for layer in (self.attn.out_proj, self.mlp[-1]):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, x: Tensor, geo: Tensor, padding: Tensor) -> Tensor:
        """x (R, N, H), geo (R, N, G), padding (R, N) True where no agent -> (R, N, H)."""
        a = self.norm_attn(x)
        x = x + self.attn(a, a, a, key_padding_mask=padding, need_weights=False)[0]
        return x + self.mlp(torch.cat([self.norm_mlp(x), geo], dim=-1))


class ConditionalJointPredictor(nn.Module):
    """(:class:`SceneContext`, intents (B, I, 2)) -> :class:`JointPrediction`."""

    def __init__(self, cfg: PredictorConfig, enc: EncoderConfig, future_steps: int, dt: float) -> None:
        super().__init__()
        self.cfg = cfg
        self.future_steps = future_steps
        self.dt = dt
        self.scale = enc.position_scale_m
        d = enc.hidden
        ctx_dim = 4 * d  # h_i = [f~_i; map_i; f_social; m]
        self.token_mlp = mlp([2, cfg.token_dim, cfg.token_dim], final_activation=True)
        self.film = nn.Linear(cfg.token_dim, 2 * ctx_dim)
        nn.init.zeros_(self.film.weight)  # FiLM starts as the identity
        nn.init.zeros_(self.film.bias)
        self.gate = ExposureGate(cfg, ctx_dim)
        # +5: token relative to the agent (its own frame), d_line, d_end and e_i (+4 conflict
        # features, appended last so a model without them widens with zero columns)
        geo_dim = 5 + (CONFLICT_FEATURES if cfg.conflict_features else 0)
        self.project = mlp([ctx_dim + geo_dim, cfg.hidden, cfg.hidden], final_activation=True)
        if cfg.token_gate:  # token-free feature x0 and the gate g of the token's residual
            self.project_free = mlp([ctx_dim, cfg.hidden, cfg.hidden], final_activation=True)
            self.token_gate = nn.Sequential(
                nn.Linear(cfg.hidden + geo_dim, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, 1)
            )
            nn.init.constant_(self.token_gate[-1].bias, cfg.token_gate_bias)
        else:
            self.project_free = self.token_gate = None
        layer = nn.TransformerEncoderLayer(
            cfg.hidden, 4, dim_feedforward=2 * cfg.hidden, dropout=enc.dropout, batch_first=True
        )
        self.interaction = (
            nn.TransformerEncoder(layer, cfg.interaction_layers, enable_nested_tensor=False)
            if cfg.interaction_layers > 0
            else None
        )
        if cfg.adapter_agent_paths and not cfg.adapter_ego_path:
            raise ValueError("PredictorConfig.adapter_agent_paths needs adapter_ego_path")
        adapter_geo = geo_dim + (CONFLICT_FEATURES if cfg.adapter_ego_path else 0)
        adapter_geo += AGENT_PATH_FEATURES if cfg.adapter_agent_paths else 0
        self.adapters = nn.ModuleList(
            AdapterBlock(cfg.hidden, adapter_geo, cfg.adapter_hidden) for _ in range(cfg.adapter_layers)
        )
        m, t, f = cfg.num_modes, future_steps, cfg.mode_feature_dim
        self.marginal_head = nn.Sequential(
            nn.Linear(cfg.hidden, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, m * (2 * t + 1 + f))
        )
        self.reaction = (
            ReactionHead(
                cfg.hidden + 4 * future_steps + 2 * CONFLICT_FEATURES,
                cfg.reaction_hidden,
                t,
                self.scale,
                cfg.reaction_heads,
            )
            if cfg.reaction_head
            else None
        )
        self.global_proj = mlp([d + cfg.token_dim, cfg.selector_hidden], final_activation=True)
        self.selector = SceneSelector(f, cfg.selector_hidden, cfg.selector_hidden)

    def _interact(self, x: Tensor, mask: Tensor) -> Tensor:
        """The Transformer over the conditioned agents of each intention: (B, I, N, H) -> same."""
        if self.interaction is None:
            return x
        b, i, n, _ = x.shape
        flat_mask = mask[:, None].expand(b, i, n).reshape(b * i, n)
        return self.interaction(x.reshape(b * i, n, -1), src_key_padding_mask=~flat_mask).reshape(b, i, n, -1)

    def _decode(
        self, x: Tensor, ctx: SceneContext, agents: int | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Conditioned agent features x (B, I, N, H) -> (marginals (B, I, N, M, T, 2) ego-frame
        positions, marginal_logits (B, I, N, M), mode_features (B, I, N, M, F)); ``agents``: only
        the first that many agents (x then (B, I, agents, H))."""
        b, i, n = x.shape[:3]
        m, t, f = self.cfg.num_modes, self.future_steps, self.cfg.mode_feature_dim
        pos, mask, vel = ctx.agent_pos[:, :agents], ctx.agent_mask[:, :agents], ctx.agent_vel[:, :agents]
        out = self.marginal_head(x).reshape(b, i, n, m, 2 * t + 1 + f)
        steps = out[..., : 2 * t].reshape(b, i, n, m, t, 2)
        local = steps.cumsum(dim=-2) * self.scale / t  # per-step residual displacements, agent frame, metres
        cos, sin = ctx.agent_heading[:, :agents, 0], ctx.agent_heading[:, :agents, 1]  # (B, N)
        c, s = cos[:, None, :, None, None], sin[:, None, :, None, None]  # (B, 1, N, 1, 1)
        world = torch.stack(
            [c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1
        )
        # Residual on constant velocity: an untrained head already predicts CV, training learns the rest.
        horizon = torch.arange(1, t + 1, device=pos.device, dtype=pos.dtype) * self.dt
        cv = pos[:, :, None] + vel[:, :, None] * horizon[:, None]  # (B, N, T, 2)
        marginals = (world + cv[:, None, :, None]) * mask[:, None, :, None, None, None]
        return marginals, out[..., 2 * t], out[..., 2 * t + 1 :]

    def forward(self, ctx: SceneContext, intents: Tensor) -> JointPrediction:
        pred, x = self.base(ctx, intents)
        if self.reaction is None:
            return pred
        delta = self.reaction(self.reaction_inputs(pred, x, ctx), ctx.agent_heading, ctx.agent_mask)
        pred.marginals = pred.marginals + delta[:, :, :, None]
        pred.scenes = pred.scenes + delta[:, :, None]
        return pred

    def reaction_inputs(self, pred: JointPrediction, x: Tensor, ctx: SceneContext) -> Tensor:
        """:func:`reaction_features` of a :meth:`base` prediction (its most likely scene under
        each intention; the ranking is shared or per intention as the predictor's)."""
        return reaction_features(
            x,
            ctx.agent_pos,
            ctx.agent_vel,
            ctx.agent_heading,
            pred.top_scene(),
            self.dt,
            self.cfg.conflict_length_m,
            self.scale,
        )

    def base(self, ctx: SceneContext, intents: Tensor) -> tuple[JointPrediction, Tensor]:
        """The prediction without the reaction head, and the conditioned agent features x
        (B, I, N, H) the marginals were decoded from."""
        if intents.dim() != 3 or intents.shape[-1] != 2 or intents.shape[0] != ctx.context.shape[0]:
            raise ValueError(
                f"intents must be (B={ctx.context.shape[0]}, I, 2) ego-frame endpoints, "
                f"got {tuple(intents.shape)}"
            )
        intents = intents.to(ctx.context.dtype)
        b, i = intents.shape[:2]
        n = ctx.agent_mask.shape[1]
        cfg = self.cfg
        mask = ctx.agent_mask  # (B, N)

        tau = self.token_mlp(intents / self.scale)  # (B, I, d_tau)
        h = ctx.agent_context()[:, None]  # (B, 1, N, 4D)
        gamma, beta = self.film(tau)[:, :, None].chunk(2, dim=-1)  # (B, I, 1, 4D) each
        u = h * (1.0 + gamma) + beta  # (B, I, N, 4D)

        pos = ctx.agent_pos
        exposure = self.gate.exposure(pos, pos[:, 0], intents)  # (B, I, N)
        u = self.gate(u, exposure)

        # Token geometry as each agent sees it: offset in the agent's heading frame and distances.
        cos, sin = ctx.agent_heading[..., 0][:, None], ctx.agent_heading[..., 1][:, None]  # (B, 1, N)
        rel = intents[:, :, None] - pos[:, None]  # (B, I, N, 2)
        rel_local = torch.stack(
            [cos * rel[..., 0] + sin * rel[..., 1], -sin * rel[..., 0] + cos * rel[..., 1]], -1
        )
        d_line = segment_distance(pos[:, None], pos[:, None, :1], intents[:, :, None])
        geo = torch.cat(
            [
                rel_local / self.scale,
                d_line[..., None] / self.scale,
                rel.norm(dim=-1, keepdim=True) / self.scale,
            ],
            dim=-1,
        )
        geo_parts = [geo, exposure[..., None]]
        if cfg.conflict_features:
            geo_parts.append(
                conflict_features(
                    pos, ctx.agent_vel, intents, self.future_steps, self.dt, cfg.conflict_length_m
                )
            )
        geo_e = torch.cat(geo_parts, dim=-1)
        x = self.project(torch.cat([u, geo_e], dim=-1))  # (B, I, N, H)
        x = self._interact(x, mask)
        if self.token_gate is not None:
            # x = x0 + g (x_k - x0): the token-free feature x0 (its own pass through the same
            # interaction layer) plus the gated change the token makes, per agent; the ego's g is 1.
            x0 = self._interact(self.project_free(h), mask)  # (B, 1, N, H)
            g = torch.sigmoid(self.token_gate(torch.cat([x, geo_e], dim=-1)))  # (B, I, N, 1)
            g = torch.cat([torch.ones_like(g[:, :, :1]), g[:, :, 1:]], dim=2)
            x = x0 + g * (x - x0)
        if len(self.adapters):
            if cfg.adapter_ego_path:
                # The ego's most likely future under each token from a first decoding: how it
                # meets each agent along the way it will drive, not the straight line (with
                # adapter_agent_paths every agent's own most likely future too).
                every = cfg.adapter_agent_paths
                seen = n if every else 1
                with torch.no_grad():  # geometry input only, as the straight-line features
                    first, first_logits, _ = self._decode(
                        x[:, :, :seen] * mask[:, None, :seen, None], ctx, agents=seen
                    )
                best = first_logits.argmax(-1)  # (B, I, seen)
                futures = first.gather(
                    3, best[..., None, None, None].expand(b, i, seen, 1, *first.shape[-2:])
                )[:, :, :, 0]  # (B, I, seen, T, 2)
                paths = torch.cat([pos[:, None, :seen, None].expand(b, i, seen, 1, 2), futures], dim=3)
                ego_path = paths[:, :, 0]
                parts = [
                    geo_e,
                    path_conflict_features(pos, ctx.agent_vel, ego_path, self.dt, cfg.conflict_length_m),
                ]
                if every:
                    parts.append(
                        agent_path_features(
                            ego_path, paths, ctx.agent_heading, cfg.conflict_length_m, self.scale
                        )
                    )
                geo_e = torch.cat(parts, dim=-1)
            rows = x.reshape(b * i, n, -1)
            geo_rows = geo_e.reshape(b * i, n, -1)
            padding = ~mask[:, None].expand(b, i, n).reshape(b * i, n)
            for block in self.adapters:
                rows = block(rows, geo_rows, padding)
            x = rows.reshape(b, i, n, -1)
        x = x * mask[:, None, :, None]
        marginals, marginal_logits, mode_features = self._decode(x, ctx)
        m, t, f = cfg.num_modes, self.future_steps, cfg.mode_feature_dim

        # Joint candidates: beam search over the top-R marginals of each agent (no gradient).
        intent_lp = marginal_logits.detach().log_softmax(-1)  # (B, I, N, M)
        all_lp, ends = intent_lp, marginals.detach()[..., -1, :]  # ends (B, I, N, M, 2)
        rows = 1 if cfg.shared_candidates else i  # candidate sets per sample
        if cfg.shared_candidates:
            all_lp, ends = all_lp.mean(1, keepdim=True), ends.mean(1, keepdim=True)
        log_probs = all_lp.reshape(b * rows, n, m)
        flat_mask = mask[:, None].expand(b, rows, n).reshape(b * rows, n)
        modes, beam_scores = beam_search(log_probs, flat_mask, cfg.beam_top_r, cfg.num_scenes)
        if cfg.candidates == "diverse":
            modes, beam_scores = diverse_candidates(
                log_probs,
                ends.reshape(b * rows, n, m, 2),
                flat_mask,
                modes,
                beam_scores,
                cfg.diverse_margin,
                cfg.diverse_min_m,
            )
        sc = cfg.num_scenes
        modes = modes.reshape(b, rows, sc, n).expand(b, i, sc, n)
        beam_scores = beam_scores.reshape(b, rows, sc).expand(b, i, sc)
        if cfg.shared_candidates:  # each intention's own log-probability of the shared combinations
            lp_of = intent_lp.gather(3, modes.transpose(2, 3))  # (B, I, N, S)
            summed_lp = (lp_of * mask[:, None, :, None]).sum(2)
            beam_scores = torch.where(torch.isfinite(beam_scores), summed_lp, beam_scores)

        # Gather each candidate's chosen features and trajectories.
        # Row (b, i, n, mode) of the flattened marginals for every (b, i, candidate, n): one
        # index_select each (see pick_rows; no expanded copy of the marginals in the graph).
        agent_row = torch.arange(b * i, device=modes.device).reshape(b, i, 1, 1) * n + torch.arange(
            n, device=modes.device
        ).reshape(1, 1, 1, n)
        rows_idx = (agent_row * m + modes).reshape(-1)  # (B * I * S * N,)
        chosen_feat = (
            mode_features.reshape(b * i * n * m, f).index_select(0, rows_idx).reshape(b, i, sc, n, f)
        )
        summed = (chosen_feat * mask[:, None, None, :, None]).sum(dim=3)  # (B, I, S, F)
        scenes = marginals.reshape(-1, t * 2).index_select(0, rows_idx).reshape(b, i, sc, n, t, 2)

        global_ctx = self.global_proj(torch.cat([ctx.context[:, None].expand(-1, i, -1), tau], dim=-1))
        scene_logits = self.selector(summed, global_ctx, beam_scores)
        if cfg.shared_candidates and cfg.shared_ranking:
            scene_logits = scene_logits.mean(1, keepdim=True).expand_as(scene_logits)
        pred = JointPrediction(
            marginals=marginals,
            marginal_logits=marginal_logits,
            mode_features=mode_features,
            exposure=exposure,
            scene_modes=modes,
            beam_scores=beam_scores,
            scene_logits=scene_logits,
            scenes=scenes,
            agent_mask=mask,
        )
        return pred, x
