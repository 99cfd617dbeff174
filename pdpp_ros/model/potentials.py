"""Differentiable geometric potentials C(Y) of the safety-guided denoiser (paper Sec. III-E).

C = w_ov·C_ov + w_obs·C_obs + w_tube·C_tube + w_end·C_end + w_sm·C_sm, each term switchable.
Scenes are ego-frame joint futures ``Y (B, S, N, T, 2)`` (``S`` scenes per sample); the scene
geometry they are scored against (agent sizes, classes, current poses, ``hard`` map pieces)
comes from a :class:`~pdpp_ros.schema.SceneBatch` through :class:`PotentialScene`.

Headings of the predicted boxes follow CONTRACT.md v1.1's kinematic rule (the motion direction
modulo pi, turning at most ``kappa_max`` per metre driven), as the overlap metric does
(``geometry.kinematic_headings``; :func:`motion_headings` is its torch twin); they are treated as
constants (no gradient), so the gradients move positions only, which keeps guidance stable.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pdpp_ros.schema import AgentClass, SceneBatch

TERMS = ("ov", "obs", "tube", "end", "sm")


@dataclass
class PotentialConfig:
    """Weights and switches of the five potentials (the ablation "Denoiser(U)" = all off)."""

    use_ov: bool = True
    use_obs: bool = True
    use_tube: bool = True
    use_end: bool = True
    use_sm: bool = True
    w_ov: float = 1.0
    w_obs: float = 1.0
    w_tube: float = 0.2
    w_end: float = 0.5
    w_sm: float = 0.1
    ov_margin_m: float = 0.1  # extra clearance added to r_i + r_j
    discs_per_agent: int = 3  # a box is covered by discs along its length for C_ov
    obs_margin_m: float = 0.2  # m_obs: clearance wanted between a box and a hard polyline
    obs_vehicles_only: bool = True  # the OR metric counts vehicle-obstacle contacts only
    obs_nearest_segments: int = 6  # hard segments considered per pose (nearest by midpoint)
    obs_subdivisions: int = 4  # points per segment for the box-to-segment distance
    exclude_ped_pairs: bool = True  # pedestrian-pedestrian contact is not an overlap (CONTRACT)
    tube_radius_m: float = 2.0  # R_tube around the ego-to-token segment l_k
    end_tolerance_m: float = 0.5  # the ego endpoint may end this far from the token for free
    dt: float = 0.4
    v_max: float = 8.0  # speeds above this (m/s) are penalised; parking-lot speeds are lower
    w_acc: float = 1.0  # acceleration term inside C_sm (relative to the speed hinge)
    default_size_m: float = 0.5  # boxes of agents with unknown size (pedestrian discs, CONTRACT)
    kappa_max: float = 0.4  # 1/m, the heading rule of CONTRACT.md v1.1 (as the metrics)
    min_step_m: float = 0.05  # v1 heading rule, unused since v1.1; kept so v1 checkpoints load

    def enabled(self) -> dict[str, float]:
        """The switched-on terms and their weights."""
        return {t: getattr(self, f"w_{t}") for t in TERMS if getattr(self, f"use_{t}")}

    @classmethod
    def unguided(cls, **overrides) -> PotentialConfig:
        """C = 0, every term of :data:`TERMS` switched off: the ablation's "Denoiser(U)"."""
        return cls(**{f"use_{t}": False for t in TERMS}, **overrides)


@dataclass
class PotentialScene:
    """The static part of a scene that C is evaluated against (``B`` samples, ``N`` agents).

    agent_mask (B, N) bool; agent_size (B, N, 2) [length, width] (unknown sizes filled in);
    is_ped (B, N) bool; current_xy (B, N, 2); current_yaw (B, N); hard (B, P, L, 2) and
    hard_mask (B, P, L) bool: the ``hard`` map pieces.
    """

    agent_mask: torch.Tensor
    agent_size: torch.Tensor
    is_ped: torch.Tensor
    current_xy: torch.Tensor
    current_yaw: torch.Tensor
    hard: torch.Tensor
    hard_mask: torch.Tensor

    @classmethod
    def from_batch(cls, batch: SceneBatch, default_size_m: float = 0.5) -> PotentialScene:
        cur = batch.past[:, :, -1]  # (B, N, 8)
        size = batch.agent_size.float()
        size = torch.where(size > 0, size, torch.full_like(size, default_size_m))
        return cls(
            agent_mask=batch.agent_mask.bool(),
            agent_size=size,
            is_ped=batch.agent_class == int(AgentClass.PEDESTRIAN),
            current_xy=cur[..., :2].float(),
            current_yaw=torch.atan2(cur[..., 3], cur[..., 2]).float(),
            hard=batch.map_hard.float(),
            hard_mask=batch.map_hard_mask.bool(),
        )

    def num_real(self) -> int:
        """The largest real agent count (agents are packed first, padding after them)."""
        return max(int(self.agent_mask.sum(-1).max()), 1)

    def trimmed(self, n: int) -> PotentialScene:
        """The scene with only the first ``n`` agent slots (drops padding, which costs nothing)."""
        agent = ("agent_mask", "agent_size", "is_ped", "current_xy", "current_yaw")
        return PotentialScene(
            **{
                k: (getattr(self, k)[:, :n] if k in agent else getattr(self, k))
                for k in self.__dataclass_fields__
            }
        )

    def index(self, idx: torch.Tensor) -> PotentialScene:
        """The scene of samples ``idx`` (a (B',) long tensor), e.g. to repeat per intention."""
        return PotentialScene(**{k: getattr(self, k)[idx] for k in self.__dataclass_fields__})


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle + torch.pi, 2 * torch.pi) - torch.pi


def motion_headings(y: torch.Tensor, start_xy: torch.Tensor, start_yaw: torch.Tensor, kappa_max: float):
    """Headings (..., T) of ``y (..., T, 2)`` starting at ``start_xy (..., 2)`` with heading
    ``start_yaw (...)`` by the kinematic rule of ``geometry.kinematic_headings`` (motion direction
    modulo pi, at most ``kappa_max * |ds|`` of turn per step); no gradient (see the module doc)."""
    y = y.detach()
    prev = torch.cat([start_xy.detach()[..., None, :].expand_as(y[..., :1, :]), y[..., :-1, :]], dim=-2)
    step = y - prev
    limit = kappa_max * step.norm(dim=-1)
    theta = torch.atan2(step[..., 1], step[..., 0])
    psi = start_yaw.detach().expand(y.shape[:-2]).clone()
    half = torch.pi / 2
    out = []
    for t in range(y.shape[-2]):
        delta = _wrap(theta[..., t] - psi)
        delta = torch.where(
            delta > half, delta - torch.pi, torch.where(delta < -half, delta + torch.pi, delta)
        )
        psi = _wrap(psi + torch.maximum(torch.minimum(delta, limit[..., t]), -limit[..., t]))
        out.append(psi)
    return torch.stack(out, dim=-1)


def _expand(scene_t: torch.Tensor, s: int) -> torch.Tensor:
    """(B, ...) -> (B, S, ...) for the scene axis."""
    return scene_t[:, None].expand(scene_t.shape[0], s, *scene_t.shape[1:])


def overlap_cost(y: torch.Tensor, scene: PotentialScene, cfg: PotentialConfig, margin: float | None = None):
    """C_ov (B, S): squared hinge on the overlap of the agents' safety discs, summed over steps
    and agent pairs. Each box is covered by ``discs_per_agent`` discs along its heading."""
    b, s, n, t, _ = y.shape
    margin = cfg.ov_margin_m if margin is None else margin
    yaw = motion_headings(y, _expand(scene.current_xy, s), _expand(scene.current_yaw, s), cfg.kappa_max)
    nd = cfg.discs_per_agent
    length, width = scene.agent_size[..., 0], scene.agent_size[..., 1]  # (B, N)
    seg = length / nd
    radius = torch.sqrt((seg / 2) ** 2 + (width / 2) ** 2)  # disc covering its slice of the box
    offs = (torch.arange(nd, device=y.device, dtype=y.dtype) + 0.5) / nd - 0.5  # (nd,)
    along = length[..., None] * offs  # (B, N, nd)
    heading = torch.stack([torch.cos(yaw), torch.sin(yaw)], dim=-1)  # (B, S, N, T, 2)
    centers = y[..., None, :] + heading[..., None, :] * _expand(along, s)[:, :, :, None, :, None]
    # centers (B, S, N, T, nd, 2) -> pairwise over agents and discs
    ci = centers.permute(0, 1, 3, 2, 4, 5).reshape(b, s, t, n * nd, 2)
    # Plain differences rather than cdist: cdist's backward is slow on CPU.
    d = torch.sqrt(((ci[..., :, None, :] - ci[..., None, :, :]) ** 2).sum(-1) + 1e-9)  # (B, S, T, N*nd, N*nd)
    r = radius[..., None].expand(b, n, nd).reshape(b, n * nd)
    need = r[:, :, None] + r[:, None, :] + margin  # (B, N*nd, N*nd)
    agent = torch.arange(n, device=y.device).repeat_interleave(nd)
    real = scene.agent_mask.repeat_interleave(nd, 1)
    pair = (agent[:, None] != agent[None, :])[None] & real[:, :, None] & real[:, None, :]
    if cfg.exclude_ped_pairs:
        ped = scene.is_ped.repeat_interleave(nd, 1)
        pair = pair & ~(ped[:, :, None] & ped[:, None, :])
    viol = (need[:, None, None] - d).clamp(min=0) * pair[:, None, None]
    # Only the deepest disc pair of each agent pair counts, so long boxes do not count 9 times.
    viol = viol.reshape(b, s, t, n, nd, n, nd).amax(dim=(4, 6))
    return 0.5 * (viol**2).sum(dim=(2, 3, 4))  # each unordered pair counted once


def _box_sdf(q: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Signed distance of points ``q (..., 2)`` (box frame) to a box with half extents ``half``."""
    a = q.abs() - half
    outside = torch.sqrt((a.clamp(min=0) ** 2).sum(-1) + 1e-9)
    inside = a.amax(dim=-1).clamp(max=0)
    return outside + inside


def obstacle_cost(y: torch.Tensor, scene: PotentialScene, cfg: PotentialConfig, margin: float | None = None):
    """C_obs (B, S): squared hinge on the clearance between each agent's rectangle and the
    nearest ``hard`` polyline (signed: negative inside the box), summed over agents and steps.

    Only poses whose nearest segment is within reach of the box are scored exactly (the rest
    cannot violate the margin), which keeps the cost proportional to the near contacts."""
    b, s, n, t, _ = y.shape
    margin = cfg.obs_margin_m if margin is None else margin
    pa, pb = scene.hard[:, :, :-1], scene.hard[:, :, 1:]  # segments (B, P, L-1, 2)
    segm = scene.hard_mask[:, :, :-1] & scene.hard_mask[:, :, 1:]
    pa, pb, segm = pa.reshape(b, -1, 2), pb.reshape(b, -1, 2), segm.reshape(b, -1)
    if pa.shape[1] == 0 or not bool(segm.any()):
        return y.new_zeros(b, s)
    k = min(cfg.obs_nearest_segments, pa.shape[1])
    pts = y.reshape(b, -1, 2)  # (B, Q, 2), Q = S*N*T
    size = _expand(scene.agent_size, s)[:, :, :, None].expand(b, s, n, t, 2).reshape(b, -1, 2)
    who = scene.agent_mask & ~scene.is_ped if cfg.obs_vehicles_only else scene.agent_mask
    who = _expand(who, s)[..., None].expand(b, s, n, t).reshape(b, -1)
    with torch.no_grad():  # choose poses and candidate segments without building a graph
        mid = (pa + pb) / 2
        seg_half = ((pb - pa).norm(dim=-1) / 2).masked_fill(~segm, 0).amax()
        dist = torch.cdist(pts.detach(), mid) + (~segm)[:, None, :] * 1e6
        reach = size.norm(dim=-1) / 2 + margin + seg_half + 0.05
        # Poses with any segment within reach, then the k nearest segments of those only: most
        # poses are far from every obstacle, and topk over all of them cost more than cdist.
        bi, qi = torch.nonzero((dist.amin(dim=-1) < reach) & who, as_tuple=True)
        if bi.numel() == 0:
            return y.new_zeros(b, s)
        near = dist[bi, qi].topk(k, dim=-1, largest=False).indices  # (C, k)
    yaw = motion_headings(y, _expand(scene.current_xy, s), _expand(scene.current_yaw, s), cfg.kappa_max)
    yaw = yaw.reshape(b, -1)[bi, qi]  # (C,)
    sel = near  # (C, k)
    ok = segm[bi[:, None], sel]
    ga, gb = pa[bi[:, None], sel], pb[bi[:, None], sel]  # (C, k, 2)
    u = torch.linspace(0, 1, cfg.obs_subdivisions + 1, device=y.device, dtype=y.dtype)
    cand = ga[..., None, :] + (gb - ga)[..., None, :] * u[:, None]  # (C, k, sub+1, 2)
    rel = cand - pts[bi, qi][:, None, None, :]
    c, sn = torch.cos(yaw)[:, None, None], torch.sin(yaw)[:, None, None]
    q = torch.stack([c * rel[..., 0] + sn * rel[..., 1], -sn * rel[..., 0] + c * rel[..., 1]], dim=-1)
    sdf = _box_sdf(q, size[bi, qi][:, None, None, :] / 2)  # (C, k, sub+1)
    sdf = sdf.masked_fill(~ok[..., None], 1e6).amin(dim=(-1, -2))  # (C,)
    viol = (margin - sdf).clamp(min=0) ** 2
    scene_of = bi * s + torch.div(qi, n * t, rounding_mode="floor")
    return y.new_zeros(b * s).index_add(0, scene_of, viol).reshape(b, s)


def _point_segment_distance(p: torch.Tensor, a: torch.Tensor, bb: torch.Tensor) -> torch.Tensor:
    ab = bb - a
    tt = (((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-9)).clamp(0, 1)
    return torch.sqrt(((p - (a + tt[..., None] * ab)) ** 2).sum(-1) + 1e-9)


def _goal(goal: torch.Tensor, s: int) -> torch.Tensor:
    """Tokens (B, 2) or (B, S, 2) -> (B, S, 2)."""
    return goal[:, None].expand(-1, s, -1) if goal.dim() == 2 else goal


def tube_cost(y: torch.Tensor, scene: PotentialScene, goal: torch.Tensor, cfg: PotentialConfig):
    """C_tube (B, S): squared hinge on the ego's distance beyond ``tube_radius_m`` from l_k, the
    segment from the ego's current position to the token ``goal (B, 2) | (B, S, 2)``."""
    g = _goal(goal, y.shape[1])
    start = scene.current_xy[:, None, 0].expand_as(g)
    d = _point_segment_distance(y[:, :, 0], start[:, :, None], g[:, :, None])  # (B, S, T)
    return ((d - cfg.tube_radius_m).clamp(min=0) ** 2).sum(-1)


def end_cost(y: torch.Tensor, scene: PotentialScene, goal: torch.Tensor, cfg: PotentialConfig):
    """C_end (B, S): squared hinge on the ego endpoint's distance from the token."""
    g = _goal(goal, y.shape[1])
    d = torch.sqrt(((y[:, :, 0, -1] - g) ** 2).sum(-1) + 1e-9)
    return (d - cfg.end_tolerance_m).clamp(min=0) ** 2


def smooth_cost(y: torch.Tensor, scene: PotentialScene, cfg: PotentialConfig):
    """C_sm (B, S): squared hinge on speeds above ``v_max`` (m/s) plus ``w_acc``·squared second
    differences of the positions (m, i.e. acceleration·dt²), from the current position on, over
    real agents. Second differences in metres rather than m/s² keep the guidance step well
    conditioned (a 1/dt⁴ factor would make it stiff)."""
    s = y.shape[1]
    start = _expand(scene.current_xy, s)[..., None, :]
    path = torch.cat([start, y], dim=-2)
    step = path[..., 1:, :] - path[..., :-1, :]  # (B, S, N, T, 2)
    second = step[..., 1:, :] - step[..., :-1, :]
    speed = torch.sqrt((step**2).sum(-1) + 1e-9) / cfg.dt
    per_agent = ((speed - cfg.v_max).clamp(min=0) ** 2).sum(-1) + cfg.w_acc * (second**2).sum((-1, -2))
    return (per_agent * _expand(scene.agent_mask, s)).sum(-1)


def potential_terms(
    y: torch.Tensor, scene: PotentialScene, goal: torch.Tensor, cfg: PotentialConfig
) -> dict[str, torch.Tensor]:
    """The switched-on terms, unweighted, each (B, S), for scenes ``y (B, S, N, T, 2)``.
    Padded agent slots after the last real agent are dropped first (they cost nothing)."""
    n = scene.num_real()
    if n < y.shape[2]:
        y, scene = y[:, :, :n], scene.trimmed(n)
    fns = {
        "ov": lambda: overlap_cost(y, scene, cfg),
        "obs": lambda: obstacle_cost(y, scene, cfg),
        "tube": lambda: tube_cost(y, scene, goal, cfg),
        "end": lambda: end_cost(y, scene, goal, cfg),
        "sm": lambda: smooth_cost(y, scene, cfg),
    }
    return {name: fns[name]() for name in cfg.enabled()}


def total_potential(y: torch.Tensor, scene: PotentialScene, goal: torch.Tensor, cfg: PotentialConfig):
    """C(Y) (B, S): the weighted sum of the switched-on terms (zeros if all are off)."""
    total = y.new_zeros(y.shape[:2])
    weights = cfg.enabled()
    for name, value in potential_terms(y, scene, goal, cfg).items():
        total = total + weights[name] * value
    return total


def collision_penalty(
    y: torch.Tensor, scene: PotentialScene, cfg: PotentialConfig, delta: float = 0.2
) -> torch.Tensor:
    """CoL_δ (B, S): the differentiable agent-agent plus agent-obstacle overlap penalty with
    clearance ``delta`` used by L_GT and L_KD (the C_ov and C_obs hinges at margin δ)."""
    n = scene.num_real()
    if n < y.shape[2]:
        y, scene = y[:, :, :n], scene.trimmed(n)
    return overlap_cost(y, scene, cfg, margin=delta) + obstacle_cost(y, scene, cfg, margin=delta)
