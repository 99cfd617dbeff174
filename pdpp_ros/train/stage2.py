"""Stage 2: train the conditional joint predictor under the ground-truth token (tokenizer frozen).

Structure for extensions (counterfactual knowledge distillation lives in ``pdpp_ros.train.ckd``):

* :meth:`Stage2Trainer.supervised_step` runs the GT branch once and returns a
  :class:`Stage2Step` (batch, contexts, tokens, k*, the GT intents and the differentiable
  :class:`~pdpp_ros.model.predictor.JointPrediction`) together with ``lambda_raw * L_SUP``.
* :meth:`Stage2Trainer.compute_loss` adds the terms of every hook in
  :attr:`Stage2Trainer.loss_hooks`, each a callable ``hook(trainer, step) -> (loss, logs)``
  (e.g. lambda_cons consistency, lambda_safe CoL, the CF branch's L_KD with probability p_cf).
  Logs of a hook are merged into the epoch logs (use distinct names).
* :attr:`Stage2Trainer.step_hooks` are called as ``hook(trainer)`` after each optimiser step
  (the EMA teacher update).
* :meth:`Stage2Trainer.student_modules` is what Stage 2 trains (the "decoder" an EMA teacher
  copies); validation uses only the supervised terms, so runs with and without CKD compare.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from pdpp_ros.model.encoder import SceneContext
from pdpp_ros.model.predictor import JointPrediction
from pdpp_ros.model.tokenizer import IntentTokens
from pdpp_ros.schema import SceneBatch
from pdpp_ros.train.loop import Trainer
from pdpp_ros.train.losses import constant_velocity, displacement, stage2_supervised_loss


@dataclass
class Stage2Step:
    """One supervised Stage 2 forward pass, handed to the loss hooks.

    batch; intent_ctx: the frozen Stage 1 context (no grad); ctx: the Stage 2 context (grad when
    the scene encoder trains); tokens: the frozen Stage 1 tokens (B, K_intent); gt_index (B,)
    k*, the token nearest the true ego endpoint; intents (B, 1, 2) its endpoint;
    prediction: the student's raw prediction under it (I = 1); sup_loss: lambda_raw * L_SUP,
    sup_logs its parts.
    """

    batch: SceneBatch
    intent_ctx: SceneContext
    ctx: SceneContext
    tokens: IntentTokens
    gt_index: Tensor
    intents: Tensor
    prediction: JointPrediction
    sup_loss: Tensor
    sup_logs: dict[str, float]


LossHook = Callable[["Stage2Trainer", Stage2Step], tuple[Tensor, dict[str, float]]]
StepHook = Callable[["Stage2Trainer"], None]


class Stage2Trainer(Trainer):
    """Supervised Stage 2 (L_SUP) with hook points for the CKD terms."""

    stage = "stage2"
    # The selector's cross-entropy targets move as the marginals improve, so the summed loss is
    # not monotone in quality; the joint minADE under the GT token picks the best epoch.
    best_metric = "min_ade"

    def __init__(self, *args, **kwargs) -> None:
        self.loss_hooks: list[LossHook] = []
        self.step_hooks: list[StepHook] = []
        super().__init__(*args, **kwargs)

    def student_modules(self) -> nn.ModuleDict:
        return self.model.stage2_modules()

    def trainable_modules(self) -> nn.ModuleDict:
        for p in self.model.parameters():
            p.requires_grad_(False)  # tokenizer, Stage 1 encoder and any denoiser stay frozen
        mods = self.student_modules()
        for p in mods.parameters():
            p.requires_grad_(True)
        return mods

    def supervised_step(self, batch: SceneBatch) -> Stage2Step:
        model = self.model
        with torch.no_grad():
            intent_ctx = model.encode_intent(batch)
            tokens = model.tokenize(intent_ctx)
            gt_index = tokens.nearest(batch.ego_endpoint())
            intents = tokens.endpoints[torch.arange(batch.batch_size, device=gt_index.device), gt_index][
                :, None
            ]
        ctx = intent_ctx if model.scene_encoder is None else model.encode(batch)
        pred = model.decode(ctx, intents)
        loss, logs = stage2_supervised_loss(pred, batch.future, batch.future_mask, self.config.stage2)
        return Stage2Step(batch, intent_ctx, ctx, tokens, gt_index, intents, pred, loss, logs)

    def compute_loss(self, batch: SceneBatch) -> tuple[Tensor, dict[str, float]]:
        step = self.supervised_step(batch)
        logs = dict(step.sup_logs)
        loss = step.sup_loss
        for hook in self.loss_hooks:
            extra, extra_logs = hook(self, step)
            loss = loss + extra
            logs.update(extra_logs)
        logs["loss"] = float(loss.detach())
        return loss, logs

    def after_step(self) -> None:
        for hook in self.step_hooks:
            hook(self)

    @torch.no_grad()
    def validation_metrics(self, batch: SceneBatch) -> dict[str, float]:
        logs = dict(self.supervised_step(batch).sup_logs)
        data = self.model.config.data
        cv = constant_velocity(batch.past.float(), batch.past_mask, data.future_steps, data.dt)
        fmask = batch.future_mask & batch.agent_mask[..., None]
        ade, _ = displacement(cv, batch.future[..., :2].float(), fmask)
        av = fmask.any(-1).float()
        per_sample = (ade * av).sum(-1) / av.sum(-1).clamp(min=1)
        has_future = av.sum(-1) > 0
        logs["cv_ade"] = float(per_sample[has_future].mean()) if bool(has_future.any()) else 0.0
        return logs


def load_stage1_into(model_path: str, share_encoder: bool | None = None):
    """A :class:`PDPP` for Stage 2 from a Stage 1 checkpoint; the Stage 2 scene encoder (unless
    shared) starts as a copy of the Stage 1 encoder."""
    from pdpp_ros.model.checkpoint import load_checkpoint
    from pdpp_ros.model.pdpp import PDPP

    payload = load_checkpoint(model_path)
    if share_encoder is not None:
        payload["config"].share_encoder = share_encoder
    state = payload["state_dict"]
    model = PDPP(payload["config"])
    missing_scene = model.scene_encoder is not None and not any(k.startswith("scene_encoder.") for k in state)
    if missing_scene or share_encoder is not None:
        state = {k: v for k, v in state.items() if not k.startswith("scene_encoder.")}
        if model.scene_encoder is not None:
            state.update(
                {
                    "scene_encoder." + k[len("encoder.") :]: v
                    for k, v in state.items()
                    if k.startswith("encoder.")
                }
            )
    payload["state_dict"] = state
    return PDPP.from_checkpoint(payload)
