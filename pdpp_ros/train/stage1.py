"""Stage 1: train the scene encoder and the ego intention tokenizer (the predictor is untouched)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from pdpp_ros.schema import SceneBatch
from pdpp_ros.train.loop import Trainer
from pdpp_ros.train.losses import stage1_loss


class Stage1Trainer(Trainer):
    """WTA endpoint regression + mode cross-entropy + diversity on the Stage 1 tokens."""

    stage = "stage1"

    def __init__(self, *args, train_encoder: bool = True, **kwargs) -> None:
        # train_encoder=False: the scene encoder stays as it is (e.g. one taken from a trained
        # model) and only the tokenizer learns on its features.
        self.train_encoder = train_encoder
        super().__init__(*args, **kwargs)

    def trainable_modules(self) -> nn.ModuleDict:
        for p in self.model.parameters():
            p.requires_grad_(False)
        mods = nn.ModuleDict(
            {"encoder": self.model.encoder, "tokenizer": self.model.tokenizer}
            if self.train_encoder
            else {"tokenizer": self.model.tokenizer}
        )
        for p in mods.parameters():
            p.requires_grad_(True)
        return mods

    def compute_loss(self, batch: SceneBatch) -> tuple[Tensor, dict[str, float]]:
        tokens = self.model.tokenize(self.model.encode_intent(batch))
        valid = batch.future_mask[:, 0].any(-1)
        return stage1_loss(tokens, batch.ego_endpoint(), valid, self.config.stage1)

    @torch.no_grad()
    def validation_metrics(self, batch: SceneBatch) -> dict[str, float]:
        tokens = self.model.tokenize(self.model.encode_intent(batch))
        target = batch.ego_endpoint()
        valid = batch.future_mask[:, 0].any(-1)
        _, logs = stage1_loss(tokens, target, valid, self.config.stage1)
        xy, _ = tokens.sorted()
        top1 = (xy[:, 0] - target).norm(dim=-1)
        # constant velocity's ego endpoint, for scale
        cur = batch.past[:, 0, -1]
        horizon = self.model.config.data.future_steps * self.model.config.data.dt
        cv = (cur[:, 0:2] + cur[:, 4:6] * horizon - target).norm(dim=-1)
        n = valid.float().sum().clamp(min=1)
        logs["top1_fde"] = float((top1 * valid).sum() / n)
        logs["cv_fde"] = float((cv * valid).sum() / n)
        return logs
