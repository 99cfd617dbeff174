"""Losses of both stages and the simple validation metrics used while training.

Stage 1 (tokenizer): winner-takes-all SmoothL1 on the endpoint token closest to the true ego
endpoint, cross-entropy towards that token, and a hinge diversity term on pairwise token
distances. Stage 2 (L_SUP): per agent, WTA SmoothL1 on the marginal closest (ADE) to its
ground truth plus mode cross-entropy; selector cross-entropy towards the joint candidate with
the lowest joint ADE. Every term is averaged over what is valid (samples with an ego future,
agents with a future, future steps with ground truth).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from pdpp_ros.model.config import Stage1LossConfig, Stage2LossConfig
from pdpp_ros.model.predictor import JointPrediction
from pdpp_ros.model.tokenizer import IntentTokens


def _logs(**values: Tensor) -> dict[str, float]:
    """A loss's named terms as plain floats, for the training log."""
    return {name: float(value.detach()) for name, value in values.items()}


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp(min=1.0)


def stage1_loss(
    tokens: IntentTokens, target: Tensor, valid: Tensor, cfg: Stage1LossConfig
) -> tuple[Tensor, dict[str, float]]:
    """tokens: endpoints (B, K, 2) + logits (B, K); target (B, 2) true ego endpoints; valid (B,) bool.

    Returns the weighted loss and its parts (floats, for logging).
    """
    dist = (tokens.endpoints - target[:, None]).norm(dim=-1)  # (B, K)
    best = dist.argmin(dim=-1)
    chosen = tokens.endpoints.gather(1, best[:, None, None].expand(-1, 1, 2))[:, 0]
    reg = F.smooth_l1_loss(chosen, target, reduction="none", beta=cfg.smooth_l1_beta_m).sum(-1)
    cls = F.cross_entropy(tokens.logits, best, reduction="none")
    k = tokens.endpoints.shape[1]
    if k > 1:
        pair = torch.cdist(tokens.endpoints, tokens.endpoints)  # (B, K, K)
        upper = torch.triu(torch.ones(k, k, dtype=torch.bool, device=pair.device), diagonal=1)
        div = torch.relu(cfg.div_margin_m - pair[:, upper]).mean(-1)
    else:
        div = torch.zeros_like(reg)
    reg_m, cls_m, div_m = _masked_mean(reg, valid), _masked_mean(cls, valid), _masked_mean(div, valid)
    loss = cfg.xy_weight * reg_m + cfg.cls_weight * cls_m + cfg.div_weight * div_m
    min_fde = _masked_mean(dist.min(-1).values, valid)
    logs = _logs(loss=loss, xy=reg_m, cls=cls_m, div=div_m, min_fde=min_fde)
    return loss, logs


def displacement(traj: Tensor, future: Tensor, future_mask: Tensor) -> tuple[Tensor, Tensor]:
    """Per-trajectory ADE and FDE over the valid steps.

    traj (..., T, 2) broadcastable against future (..., T, 2) with mask (..., T).
    Returns (ade, fde), each (...); 0 where an agent has no valid step. The FDE is taken at the
    last valid step.
    """
    err = (traj - future).norm(dim=-1)
    m = future_mask.to(err.dtype)
    ade = (err * m).sum(-1) / m.sum(-1).clamp(min=1.0)
    steps = torch.arange(future_mask.shape[-1], device=err.device).expand(future_mask.shape)
    last = torch.where(future_mask, steps, torch.full_like(steps, -1)).max(-1).values.clamp(min=0)
    fde = err.gather(-1, torch.broadcast_to(last, err.shape[:-1])[..., None])[..., 0]
    fde = torch.where(torch.broadcast_to(future_mask.any(-1), fde.shape), fde, torch.zeros_like(fde))
    ade = torch.broadcast_to(ade, fde.shape)
    return ade, fde


def stage2_supervised_loss(
    pred: JointPrediction,
    future: Tensor,
    future_mask: Tensor,
    cfg: Stage2LossConfig,
    pair_weight: Tensor | None = None,
    modes: Tensor | None = None,
    scene_target: Tensor | None = None,
) -> tuple[Tensor, dict[str, float]]:
    """L_SUP on a prediction for I intentions.

    pred: :class:`JointPrediction` with marginals (B, I, N, M, T, 2), scenes (B, I, S, N, T, 2);
    future (B, N, T, >=2) ground truth positions (ego frame) shared by the I intentions, or
    (B, I, N, T, >=2) one per intention (counterfactual futures); future_mask (B, N, T) or
    (B, I, N, T) likewise. pair_weight (B, I): a weight per (sample, intention) (default 1;
    0 leaves a pair out). modes (B, I, N): the marginal each agent's WTA terms train, where
    >= 0 (paired counterfactual supervision gives the factual winner); elsewhere the mode with
    the lowest ADE. scene_target (B, I): the candidate the selector's cross-entropy trains
    towards, where >= 0 (else the one with the lowest joint ADE). Returns ``lambda_raw * L_SUP``
    and its parts.
    """
    b, i, n, m, t, _ = pred.marginals.shape
    if future.dim() == 4:
        future, future_mask = future[:, None], future_mask[:, None]
    gt = future[..., :2].float().expand(b, i, n, t, 2)
    fmask = (future_mask & pred.agent_mask[:, None, :, None]).expand(b, i, n, t)
    agent_valid = fmask.any(-1)  # (B, I, N)
    pw = torch.ones(b, i, device=gt.device) if pair_weight is None else pair_weight.to(gt.dtype)

    # Marginals: WTA on the mode with the lowest ADE, per agent.
    ade_m, _ = displacement(pred.marginals, gt[:, :, :, None], fmask[:, :, :, None])  # (B, I, N, M)
    best = ade_m.argmin(dim=-1)  # (B, I, N)
    if modes is not None:
        best = torch.where(modes >= 0, modes, best)
    idx = best[..., None, None, None].expand(b, i, n, 1, t, 2)
    chosen = pred.marginals.gather(3, idx)[:, :, :, 0]  # (B, I, N, T, 2)
    step_err = F.smooth_l1_loss(chosen, gt, reduction="none", beta=cfg.smooth_l1_beta_m).sum(-1)
    weight = torch.ones(n, device=gt.device)
    weight[0] = cfg.ego_weight
    step_w = fmask * weight[:, None] * pw[:, :, None, None]
    reg = (step_err * step_w).sum() / step_w.sum().clamp(min=1e-6)
    cls_all = F.cross_entropy(pred.marginal_logits.reshape(-1, m), best.reshape(-1), reduction="none")
    agent_w = (agent_valid * weight * pw[:, :, None]).reshape(-1)
    cls = (cls_all * agent_w).sum() / agent_w.sum().clamp(min=1e-6)

    # Selector: cross-entropy towards the candidate with the lowest joint ADE.
    ade_s, fde_s = displacement(pred.scenes, gt[:, :, None], fmask[:, :, None])  # (B, I, S, N)
    av = agent_valid[:, :, None].to(ade_s.dtype)
    joint_ade = (ade_s * av).sum(-1) / av.sum(-1).clamp(min=1.0)  # (B, I, S)
    joint_fde = (fde_s * av).sum(-1) / av.sum(-1).clamp(min=1.0)
    valid_scene = torch.isfinite(pred.scene_logits)
    target = joint_ade.masked_fill(~valid_scene, float("inf")).argmin(-1)  # (B, I)
    if scene_target is not None:
        target = torch.where(scene_target >= 0, scene_target, target)
    sv = agent_valid.any(-1)  # (B, I)
    sel_all = F.cross_entropy(
        pred.scene_logits.reshape(-1, pred.scene_logits.shape[-1]), target.reshape(-1), reduction="none"
    ).reshape(b, i)
    sel_w = sv * pw
    sel = (sel_all * sel_w).sum() / sel_w.sum().clamp(min=1e-6)

    sup = cfg.marginal_reg_weight * reg + cfg.marginal_cls_weight * cls + cfg.selector_weight * sel
    loss = cfg.raw_weight * sup
    min_ade, min_fde = (_masked_mean(d.min(-1).values, sv) for d in (joint_ade, joint_fde))
    logs = _logs(loss=loss, marg_reg=reg, marg_cls=cls, selector=sel, min_ade=min_ade, min_fde=min_fde)
    return loss, logs


def best_modes(pred: JointPrediction, future: Tensor, future_mask: Tensor) -> Tensor:
    """(B, I, N) each agent's WTA marginal (lowest ADE) against future (B, N, T, >=2), mask
    (B, N, T); -1 where the agent has no valid future step."""
    fmask = future_mask & pred.agent_mask[..., None]
    gt = future[..., :2].float()[:, None, :, None]
    ade_m, _ = displacement(pred.marginals, gt, fmask[:, None, :, None])  # (B, I, N, M)
    best = ade_m.argmin(dim=-1)
    return torch.where(fmask.any(-1)[:, None], best, torch.full_like(best, -1))


def best_scenes(pred: JointPrediction, future: Tensor, future_mask: Tensor) -> Tensor:
    """(B, I) the candidate with the lowest joint ADE (over agents with a future) against
    future (B, N, T, >=2) / mask (B, N, T); -1 where no agent has one."""
    fmask = future_mask & pred.agent_mask[..., None]
    gt = future[..., :2].float()[:, None, None]
    ade_s, _ = displacement(pred.scenes, gt, fmask[:, None, None])  # (B, I, S, N)
    av = fmask.any(-1)[:, None, None].to(ade_s.dtype)
    joint = (ade_s * av).sum(-1) / av.sum(-1).clamp(min=1.0)
    best = joint.masked_fill(~torch.isfinite(pred.scene_logits), float("inf")).argmin(-1)
    return torch.where(fmask.any(-1).any(-1)[:, None], best, torch.full_like(best, -1))


def reaction_loss(
    pred_fac: JointPrediction,
    pred_cf: JointPrediction,
    modes: Tensor,
    future: Tensor,
    future_mask: Tensor,
    cf_future: Tensor,
    cf_future_mask: Tensor,
    pair_weight: Tensor,
    react_m: float,
) -> tuple[Tensor, dict[str, float]]:
    """The what-if reaction of each non-ego agent, supervised on one marginal (paired modes).

    pred_fac: the prediction under k_fac (I = 1); pred_cf under the K pairs' k_cf (I = K);
    modes (B, N): the factual WTA marginal (-1: none); future (B, N, T, >=2) / mask (B, N, T)
    factual; cf_future (B, K, N, T, >=2) / mask (B, K, N, T); pair_weight (B, K).
    The predicted reaction is marginal ``modes`` under k_cf minus the same marginal under k_fac;
    its target is y_cf - y_fac (CONTRACT.md's r_i). The loss is the mean step distance
    |r_hat - r| over reacting agents (max_t |r| > react_m) plus the same mean over the other
    agents, so the holding agents (spurious shift) and the few reacting ones weigh alike.
    Returns the sum and its parts; the baseline |r| (predicting no reaction) is logged beside.
    """
    b, k, n, m, t, _ = pred_cf.marginals.shape
    safe = modes.clamp(min=0)[:, None, :, None, None, None].expand(b, 1, n, 1, t, 2)
    fac = pred_fac.marginals.gather(3, safe)[:, :, :, 0]  # (B, 1, N, T, 2)
    cf = pred_cf.marginals.gather(3, safe.expand(b, k, n, 1, t, 2))[:, :, :, 0]  # (B, K, N, T, 2)
    truth = cf_future[..., :2].float() - future[:, None, ..., :2].float()
    both = cf_future_mask & future_mask[:, None] & pred_cf.agent_mask[:, None, :, None]
    both = both & (modes >= 0)[:, None, :, None] & (pair_weight > 0)[:, :, None, None]
    both[:, :, 0] = False  # the ego's change is the intervention, not a reaction
    err = ((cf - fac) - truth).square().sum(-1).add(1e-6).sqrt()  # (B, K, N, T)
    size = truth.norm(dim=-1)
    reacting = ((size * both).amax(-1) > react_m)[..., None] & both
    others = both & ~reacting
    w = pair_weight.to(err.dtype)[:, :, None, None]
    react_err = (err * reacting * w).sum() / (reacting * w).sum().clamp(min=1e-6)
    hold_err = (err * others * w).sum() / (others * w).sum().clamp(min=1e-6)
    base = (size * reacting).sum() / reacting.sum().clamp(min=1)
    loss = react_err + hold_err
    logs = _logs(react_loss=loss, react_err=react_err, react_base=base, hold_shift=hold_err)
    return loss, logs


def constant_velocity(past: Tensor, past_mask: Tensor, future_steps: int, dt: float) -> Tensor:
    """Constant-velocity baseline from the current state: (B, N, T_p, 8) -> (B, N, T_f, 2)."""
    cur = past[:, :, -1]
    t = torch.arange(1, future_steps + 1, device=past.device, dtype=past.dtype) * dt
    return cur[:, :, None, 0:2] + cur[:, :, None, 4:6] * t[:, None]
