"""``pdpp-train reaction-head``: train the predictor's reaction head on counterfactual pairs.

A trained model gains a :class:`~pdpp_ros.model.predictor.ReactionHead` (zero at first, so it
predicts what it did) and everything else stays frozen. Because nothing before the head
changes, its inputs (:meth:`ConditionalJointPredictor.reaction_inputs`) and the most likely
scene it corrects are computed once per pair token and cached; the head then trains for many
epochs on the cache, at a small fraction of a Stage 2 epoch each. This is the point: a full
Stage 2 epoch on 2 CPU cores takes ~15 minutes, and the reaction error of warm-started Stage 2
runs stopped improving with more data (``models/README.md``), while the head fits the
reaction directly.

Each (sample, alternative goal) pair contributes, for every non-ego agent, the most likely
scene's future under k_fac and under k_cf (CONTRACT.md's what-if tokens) moved by the head,
and the loss is the mean step distance of each to its own future (y_fac, y_cf) plus
``react_weight`` times that of the predicted reaction to the true one, r = y_cf - y_fac. The
epoch kept is the one with the lowest reaction error over no reaction on held-out pairs (the
last ``val_fraction`` of the samples, pooled as CONTRACT.md's RE / RE_0). With ``heads`` > 1,
that many heads train one after another on the same cache and the model keeps their mean
(``PredictorConfig.reaction_heads``), which lowered the held-out figure more than more data did.
"""

from __future__ import annotations

import argparse
import copy
import math
import shlex
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from pdpp_ros.evaluate.evaluation import iterate_batches
from pdpp_ros.evaluate.whatif import whatif_tokens
from pdpp_ros.model.checkpoint import CheckpointError, load_checkpoint, load_widened
from pdpp_ros.model.pdpp import PDPP


@dataclass
class ReactionTrainConfig:
    """How the head trains (the defaults are the shipped head's run, ``models/README.md``)."""

    epochs: int = 8
    lr: float = 1e-3  # peak of a one-cycle schedule
    weight_decay: float = 1e-4
    batch_pairs: int = 256
    react_weight: float = 2.0  # weight of |r_hat - r|
    # weight of the two accuracy terms |y_hat - y| under k_fac and k_cf (they pin the offset the
    # reaction term leaves free). 0.1 is the shipped run's; 1.0 was tried only on 5,000 samples,
    # where both overfitted at once (held-out RE / RE_0 after epoch 1: 0.652 at 1.0, 0.659 at 0.1)
    acc_weight: float = 0.1
    reacting_boost: float = 10.0  # a reacting agent's weight in the reaction term (others: 1)
    react_m: float = 0.5  # an agent reacts when max_t |r| exceeds this (CONTRACT.md)
    val_fraction: float = 0.1
    seed: int = 0  # head n of ``heads`` starts from seed + n (its initial weights and pair order)
    # heads trained one after another on the same cache and averaged (their outputs' mean,
    # PredictorConfig.reaction_heads; :func:`average_heads`): fifteenth session, two heads of
    # different data lowered cf_test RE / RE_0 from 0.617 / 0.618 to 0.608
    heads: int = 1


@dataclass
class PairCache:
    """The head's cached inputs and targets, one row per real non-ego agent: the head is the same
    function for every agent (:meth:`ReactionHead.agent_offsets`), so padding and the ego are
    left out (a sample has 16 agent slots and ~5.5 real non-ego agents).

    Unit rows, one per (sample, token, agent): ``features`` (R, F) float16, ``top`` (R, T, 2) the
    agent's future in the most likely scene, ``heading`` (R, 2). Pair rows, one per (pair,
    agent): ``fac_row`` / ``cf_row`` (Q,) into the unit rows under k_fac and k_cf, ``future`` /
    ``cf_future`` (Q, T, 2) and ``future_mask`` / ``cf_mask`` (Q, T). Pairs: ``sample`` (P,) the
    sample's index, ``start`` / ``count`` (P,) its pair rows."""

    features: Tensor
    top: Tensor
    heading: Tensor
    fac_row: Tensor
    cf_row: Tensor
    future: Tensor
    future_mask: Tensor
    cf_future: Tensor
    cf_mask: Tensor
    sample: Tensor
    start: Tensor
    count: Tensor

    @property
    def pairs(self) -> int:
        return int(self.sample.shape[0])


def with_reaction_head(model: PDPP, hidden: int | None = None, fresh: bool = False) -> PDPP:
    """A copy of ``model`` with a (zero) reaction head; a model that has one is copied as it is,
    unless ``fresh``: then its head (or heads) gives way to one zero head."""
    cfg = copy.deepcopy(model.config)
    if cfg.predictor.reaction_head and not fresh:
        return copy.deepcopy(model)
    cfg.predictor.reaction_head = True
    cfg.predictor.reaction_heads = 1
    if hidden is not None:
        cfg.predictor.reaction_hidden = hidden
    new = PDPP(cfg)
    if model.denoiser is not None:
        new.attach_denoiser(copy.deepcopy(model.denoiser), dict(model.denoiser_config or {}))
    kept = {k: v for k, v in model.state_dict().items() if not k.startswith("predictor.reaction.")}
    load_widened(new, kept, new_modules=("predictor.reaction.",))
    new.meta = dict(getattr(model, "meta", {}) or {})
    return new.eval()


@torch.inference_mode()
def collect_pairs(
    model: PDPP, dataset, max_samples: int | None = None, batch_size: int = 64, progress: bool = True
) -> PairCache:
    """The :class:`PairCache` of every counterfactual pair in ``dataset`` (first ``max_samples``)."""
    from tqdm import tqdm

    model.eval()
    pred_mod = model.predictor
    parts: dict[str, list] = {k: [] for k in PairCache.__dataclass_fields__}
    total = len(dataset) if max_samples is None else min(len(dataset), max_samples)
    bar = tqdm(
        iterate_batches(dataset, batch_size, max_samples),
        total=-(-total // batch_size),
        desc="reaction pairs",
        unit="batch",
        disable=not progress,
    )
    unit_rows = pair_rows = 0
    for idx, batch in bar:
        if not (batch.cf_valid.numel() and bool(batch.cf_valid.any())):
            continue
        ctx = model.encode(batch)
        intent_xy, _ = model.tokenize(
            ctx if model.scene_encoder is None else model.encode_intent(batch)
        ).sorted()
        pred, x = pred_mod.base(ctx, intent_xy)
        feats = pred_mod.reaction_inputs(pred, x, ctx)  # (B, I, N, F)
        top = pred.top_scene()  # (B, I, N, T, 2): what the head corrects
        b_, i_, n_, t_ = top.shape[:4]
        agents = ctx.agent_mask.clone()
        agents[:, 0] = False  # the head never moves the ego
        valid = batch.cf_valid.cpu().numpy()
        bs, ks = np.nonzero(valid)
        future = batch.future.cpu().numpy()[bs]
        future_mask = batch.future_mask.cpu().numpy()[bs]
        cf_future = batch.cf_future.cpu().numpy()[bs, ks]
        cf_mask = batch.cf_future_mask.cpu().numpy()[bs, ks]
        k_fac, k_cf = whatif_tokens(intent_xy.cpu().numpy()[bs], future, future_mask, cf_future, cf_mask)
        keys = np.concatenate([bs * i_ + k_fac, bs * i_ + k_cf])
        uniq, inverse = np.unique(keys, return_inverse=True)
        uniq_t = torch.as_tensor(uniq)
        unit_agents = agents[torch.as_tensor(uniq // i_)]  # (U, N)
        row_of = torch.full(unit_agents.shape, -1, dtype=torch.long)
        row_of[unit_agents] = torch.arange(int(unit_agents.sum())) + unit_rows
        parts["features"].append(feats.reshape(b_ * i_, n_, -1)[uniq_t][unit_agents].to(torch.float16))
        parts["top"].append(top.reshape(b_ * i_, n_, t_, 2)[uniq_t][unit_agents].float())
        parts["heading"].append(ctx.agent_heading[torch.as_tensor(uniq // i_)][unit_agents].float())
        p = len(bs)
        pair_agents = agents[torch.as_tensor(bs)]  # (P, N); a pair's two units share its sample's agents
        parts["fac_row"].append(row_of[torch.as_tensor(inverse[:p])][pair_agents])
        parts["cf_row"].append(row_of[torch.as_tensor(inverse[p:])][pair_agents])
        parts["future"].append(torch.as_tensor(future[..., :2], dtype=torch.float32)[pair_agents])
        parts["future_mask"].append(torch.as_tensor(future_mask)[pair_agents])
        parts["cf_future"].append(torch.as_tensor(cf_future[..., :2], dtype=torch.float32)[pair_agents])
        parts["cf_mask"].append(torch.as_tensor(cf_mask)[pair_agents])
        count = pair_agents.sum(1)
        parts["sample"].append(torch.as_tensor(idx[bs]))
        parts["start"].append(torch.cumsum(count, 0) - count + pair_rows)
        parts["count"].append(count)
        unit_rows += int(unit_agents.sum())
        pair_rows += int(count.sum())
    if not parts["sample"]:
        raise ValueError("the data has no counterfactual pairs (simulate it with --counterfactuals)")
    return PairCache(**{k: torch.cat(v) for k, v in parts.items()})


def merge_caches(caches: list[PairCache], sample_offsets: list[int]) -> PairCache:
    """One :class:`PairCache` of several (e.g. one per data directory): each cache's pair rows keep
    pointing at its own unit rows, and its sample ids are shifted by its ``sample_offsets`` entry."""
    unit_offset = pair_offset = 0
    shifted = []
    for cache, sample_offset in zip(caches, sample_offsets, strict=True):
        part = copy.copy(cache)
        part.fac_row = cache.fac_row + unit_offset
        part.cf_row = cache.cf_row + unit_offset
        part.start = cache.start + pair_offset
        part.sample = cache.sample + sample_offset
        unit_offset += int(cache.features.shape[0])
        pair_offset += int(cache.future.shape[0])
        shifted.append(part)
    fields = PairCache.__dataclass_fields__
    return PairCache(**{k: torch.cat([getattr(c, k) for c in shifted]) for k in fields})


def agent_rows(cache: PairCache, pairs: Tensor) -> Tensor:
    """The pair rows (one per agent) of ``pairs``, in their order."""
    count = cache.count[pairs]
    first = torch.repeat_interleave(cache.start[pairs] - (torch.cumsum(count, 0) - count), count)
    return first + torch.arange(int(count.sum()))


def pair_outputs(head, cache: PairCache, rows: Tensor) -> tuple[Tensor, Tensor]:
    """The head-corrected most likely futures (Q, T, 2) of pair rows ``rows`` under k_fac and k_cf."""
    uf, uc = cache.fac_row[rows], cache.cf_row[rows]
    feats = torch.stack([cache.features[uf], cache.features[uc]], 1).float()  # (Q, 2, F)
    delta = head.agent_offsets(feats, cache.heading[uf][:, None])  # (Q, 2, T, 2)
    return cache.top[uf] + delta[:, 0], cache.top[uc] + delta[:, 1]


def pair_masks(cache: PairCache, rows: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Steps of pair rows ``rows`` known under the factual future, the counterfactual one, and both (Q, T)."""
    fac, cf = cache.future_mask[rows], cache.cf_mask[rows]
    return fac, cf, fac & cf


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    return (values * mask).sum() / mask.sum().clamp(min=1)


def agent_reaction_terms(
    pred_fac: Tensor, pred_cf: Tensor, cache: PairCache, rows: Tensor, react_m: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per pair row ``rows`` (Q,), as CONTRACT.md pools them: the mean step distance of
    the predicted reaction to r = y_cf - y_fac, the same of r itself (RE_0's term), whether the
    agent reacts (max |r| > ``react_m``), and whether it takes part (a step known in both)."""
    _, _, both = pair_masks(cache, rows)
    r = cache.cf_future[rows] - cache.future[rows]
    r_norm = r.norm(dim=-1) * both
    steps = both.sum(-1).clamp(min=1)
    error = (((pred_cf - pred_fac) - r).norm(dim=-1) * both).sum(-1) / steps
    considered = both.any(-1)
    return error, r_norm.sum(-1) / steps, (r_norm.amax(-1) > react_m) & considered, considered


def pair_loss(head, cache: PairCache, pairs: Tensor, cfg: ReactionTrainConfig) -> Tensor:
    rows = agent_rows(cache, pairs)
    pred_fac, pred_cf = pair_outputs(head, cache, rows)
    fac, cf, _ = pair_masks(cache, rows)
    y_fac, y_cf = cache.future[rows], cache.cf_future[rows]
    acc = masked_mean((pred_fac - y_fac).norm(dim=-1), fac) + masked_mean((pred_cf - y_cf).norm(dim=-1), cf)
    error, _, reacting, considered = agent_reaction_terms(pred_fac, pred_cf, cache, rows, cfg.react_m)
    weight = (1.0 + (cfg.reacting_boost - 1.0) * reacting.to(error.dtype)) * considered
    react = (error * weight).sum() / weight.sum().clamp(min=1)
    return cfg.acc_weight * acc + cfg.react_weight * react


@torch.no_grad()
def reaction_scores(
    head, cache: PairCache, pairs: Tensor, react_m: float = 0.5, chunk: int = 2048
) -> dict[str, float]:
    """CONTRACT.md's RE / RE_0 over the reacting agents of ``pairs`` and the factual ADE of the
    corrected most likely scene (non-ego agents), pooled over the pairs."""
    err = base = ade = ade_n = 0.0
    for start in range(0, len(pairs), chunk):
        sel = agent_rows(cache, pairs[start : start + chunk])
        pred_fac, pred_cf = pair_outputs(head, cache, sel)
        error, r0, reacting, _ = agent_reaction_terms(pred_fac, pred_cf, cache, sel, react_m)
        err += float(error[reacting].sum())
        base += float(r0[reacting].sum())
        fac, _, _ = pair_masks(cache, sel)
        d = (pred_fac - cache.future[sel]).norm(dim=-1) * fac
        ade += float(d.sum())
        ade_n += float(fac.sum())
    return {"re_ratio": err / max(base, 1e-9), "factual_ade": ade / max(ade_n, 1.0)}


def held_out_split(cache: PairCache, val_fraction: float) -> tuple[Tensor, Tensor]:
    """The training pairs and the held-out ones (those of the last ``val_fraction`` of the
    samples; with 0, the training pairs stand in for them)."""
    samples = torch.unique(cache.sample)
    n_val = max(1, int(round(len(samples) * val_fraction))) if val_fraction > 0 else 0
    is_val = torch.isin(cache.sample, samples[len(samples) - n_val :] if n_val else samples[:0])
    train_rows = torch.nonzero(~is_val).flatten()
    if len(train_rows) == 0:
        raise ValueError("no training pairs left after the held-out split")
    return train_rows, (torch.nonzero(is_val).flatten() if n_val else train_rows)


def average_heads(models: list[PDPP]) -> PDPP:
    """One model whose reaction head outputs the mean of ``models``' single heads
    (``PredictorConfig.reaction_heads`` = their number). The models must be the same model apart
    from their heads (e.g. heads trained on one frozen model), each with one head of one width."""
    if not models:
        raise ValueError("no models to average")
    first = models[0]
    others = {k: v for k, v in first.state_dict().items() if not k.startswith("predictor.reaction.")}
    for m in models[1:]:
        for k, v in m.state_dict().items():
            if not k.startswith("predictor.reaction.") and not torch.equal(v, others[k]):
                raise ValueError(f"the models differ outside their reaction heads ({k})")
    heads = [m.predictor.reaction for m in models]
    if any(h is None or h.heads != 1 for h in heads):
        raise ValueError("average_heads takes models with one reaction head each")
    widths = {h.net[0].out_features for h in heads}
    if len(widths) != 1:
        raise ValueError(f"the heads have different widths {sorted(widths)}")
    cfg = copy.deepcopy(first.config)
    cfg.predictor.reaction_heads = len(heads)
    new = PDPP(cfg)
    if first.denoiser is not None:
        new.attach_denoiser(copy.deepcopy(first.denoiser), dict(first.denoiser_config or {}))
    state = dict(others)
    state.update({f"predictor.reaction.net.{k}": v for k, v in heads[0].net.state_dict().items()})
    rest = [h.net for h in heads[1:]]
    if rest:  # nn.Linear keeps (out, in); the stacked layers are (in, out) for x @ w
        for n, layer in enumerate((0, 2, 4)):
            state[f"predictor.reaction.more.{2 * n}"] = torch.stack([net[layer].weight.T for net in rest])
            state[f"predictor.reaction.more.{2 * n + 1}"] = torch.stack([net[layer].bias for net in rest])
    new.load_state_dict(state)
    new.meta = dict(getattr(first, "meta", {}) or {})
    return new.eval()


def train_head(
    model: PDPP,
    cache: PairCache,
    cfg: ReactionTrainConfig,
    progress: bool = True,
    on_epoch: Callable[[dict[str, float]], None] | None = None,
) -> tuple[PDPP, list[dict[str, float]]]:
    """Train ``model``'s reaction head (everything else frozen) on ``cache``; returns the model
    with the best epoch's head (by held-out RE / RE_0) and each epoch's figures (epoch 0: before)."""
    from tqdm import tqdm

    head = model.predictor.reaction
    if head is None:
        raise ValueError("the model has no reaction head (with_reaction_head adds one)")
    gen = torch.Generator().manual_seed(cfg.seed)
    train_rows, val_rows = held_out_split(cache, cfg.val_fraction)
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = max(1, math.ceil(len(train_rows) / cfg.batch_pairs))
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=cfg.lr, total_steps=max(1, cfg.epochs * steps_per_epoch), pct_start=0.1
    )
    train_probe = train_rows[:20000]  # the training figure on a fixed subset, to stay cheap

    def scored(epoch: int, loss: float) -> dict[str, float]:
        head.eval()
        row = {"epoch": epoch, "train_loss": loss}
        row["train_re_ratio"] = reaction_scores(head, cache, train_probe, cfg.react_m)["re_ratio"]
        row.update(_prefixed(reaction_scores(head, cache, val_rows, cfg.react_m)))
        if on_epoch is not None:
            on_epoch(row)
        return row

    history = [scored(0, float("nan"))]
    best = (history[0]["val_re_ratio"], copy.deepcopy(head.state_dict()), 0)
    bar = tqdm(range(1, cfg.epochs + 1), desc="reaction head", unit="epoch", disable=not progress)
    for epoch in bar:
        head.train()
        order = train_rows[torch.randperm(len(train_rows), generator=gen)]
        total = 0.0
        for start in range(0, len(order), cfg.batch_pairs):
            loss = pair_loss(head, cache, order[start : start + cfg.batch_pairs], cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach())
        row = scored(epoch, total / steps_per_epoch)
        history.append(row)
        bar.set_postfix(val_re=f"{row['val_re_ratio']:.3f}", ade=f"{row['val_factual_ade']:.3f}")
        if row["val_re_ratio"] < best[0]:
            best = (row["val_re_ratio"], copy.deepcopy(head.state_dict()), epoch)
    head.load_state_dict(best[1])
    head.eval()
    model.meta = dict(model.meta or {})
    model.meta["reaction_head_best_epoch"] = best[2]
    return model, history


def train_reaction_heads(
    start: PDPP,
    cache: PairCache,
    cfg: ReactionTrainConfig,
    hidden: int | None = None,
    progress: bool = True,
    on_epoch: Callable[[dict[str, float]], None] | None = None,
) -> tuple[PDPP, list[list[dict[str, float]]], dict[str, float] | None]:
    """``cfg.heads`` heads on ``start`` (seeds ``cfg.seed`` + n), each by :func:`train_head`, and
    with more than one their average (:func:`average_heads`). Returns the model, each head's
    history and the averaged head's held-out figures (None for one head); the model's
    ``meta["reaction_head_best_epochs"]`` lists the epoch kept of each head. A single head that
    ``start`` has goes on training when ``cfg.heads`` is 1; otherwise the heads start from zero
    (a head of ``start`` is replaced)."""
    old = start.predictor.reaction
    fresh = cfg.heads > 1 or (old is not None and old.heads > 1)
    if fresh and old is not None:
        print("[reaction-head] the model's reaction head is replaced by new heads", flush=True)
    members, histories = [], []
    for n in range(cfg.heads):
        member_cfg = replace(cfg, seed=cfg.seed + n)
        torch.manual_seed(member_cfg.seed)  # the head's initial weights
        member = with_reaction_head(start, hidden, fresh=fresh)
        if cfg.heads > 1:
            print(f"[reaction-head] head {n + 1} of {cfg.heads} (seed {member_cfg.seed})", flush=True)
        member, history = train_head(member, cache, member_cfg, progress=progress, on_epoch=on_epoch)
        members.append(member)
        histories.append(history)
    model = members[0] if cfg.heads == 1 else average_heads(members)
    model.meta = dict(model.meta or {})
    model.meta["reaction_head_best_epochs"] = [m.meta.get("reaction_head_best_epoch") for m in members]
    averaged = None
    if cfg.heads > 1:
        _, val_rows = held_out_split(cache, cfg.val_fraction)
        averaged = _prefixed(reaction_scores(model.predictor.reaction, cache, val_rows, cfg.react_m))
    return model, histories, averaged


def _prefixed(scores: dict[str, float]) -> dict[str, float]:
    return {f"val_{k}": v for k, v in scores.items()}


def plot_history(
    histories: list[list[dict[str, float]]], path: Path, averaged: dict[str, float] | None = None
) -> None:
    """Each head's epochs; ``averaged``: the averaged head's held-out figures (a dashed line)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for ax, key, label in zip(
        axes,
        ("train_loss", "val_re_ratio", "val_factual_ade"),
        ("training loss", "held-out RE / RE_0", "held-out factual ADE, top scene [m]"),
        strict=True,
    ):
        for n, history in enumerate(histories):
            ax.plot([h["epoch"] for h in history], [h[key] for h in history], marker=".", label=f"head {n}")
        if averaged is not None and key in averaged:
            ax.axhline(averaged[key], color="k", ls="--", lw=1, label="averaged heads")
        ax.set_xlabel("epoch")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    if len(histories) > 1:
        axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def reaction_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pdpp-train reaction-head",
        description="Give a trained model a reaction head and train it on counterfactual pairs "
        "(everything else frozen, inputs cached once).",
    )
    p.add_argument("--model", type=Path, required=True, help="the trained model to start from")
    p.add_argument("--data", type=Path, nargs="+", required=True, help="simulated data with counterfactuals")
    p.add_argument("--out", type=Path, required=True, help="where the model with the trained head goes")
    p.add_argument("--max-samples", type=int, default=None, help="per data directory")
    p.add_argument("--hidden", type=int, default=None, help="head width (default: the config's)")
    p.add_argument("--batch-size", type=int, default=64, help="samples per batch while caching")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="keep the cached pairs in this file and reuse them when it was made from the same "
        "--model, --data and --max-samples (another run of the head's training skips the caching)",
    )
    p.add_argument("--no-progress", action="store_true")
    defaults = ReactionTrainConfig()
    for name, value in asdict(defaults).items():
        p.add_argument("--" + name.replace("_", "-"), type=type(value), default=value)
    return p


def reaction_main(argv: list[str]) -> int:
    from pdpp_ros.shards import ShardDataset, read_manifest

    args = reaction_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = ReactionTrainConfig(**{k: getattr(args, k) for k in asdict(ReactionTrainConfig())})
    try:
        payload = load_checkpoint(args.model)
        model = with_reaction_head(PDPP.from_checkpoint(payload), args.hidden)
        # Only the manifests now: each directory is loaded when its turn comes and dropped after
        # (ten 60,000-sample directories held at once took 18 GiB before a pair was cached).
        sizes = [int(read_manifest(d)["samples"]) for d in args.data]
    except (CheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"pdpp-train reaction-head: error: {exc}", file=sys.stderr)
        return 2
    t0 = time.time()
    made_from = {
        "model": str(args.model),
        "model_bytes": args.model.stat().st_size,
        "data": [str(d) for d in args.data],
        "max_samples": args.max_samples,
        "layout": "agent rows",  # caches of the fourteenth session (padded scenes) are made again
    }
    cache = None
    if args.cache is not None and args.cache.exists():
        stored = torch.load(args.cache, weights_only=False)
        if stored.get("made_from") == made_from:
            cache = stored["cache"]
            print(f"[reaction-head] pairs read from {args.cache}")
        else:
            print(f"[reaction-head] {args.cache} was made from other inputs: caching again")
    if cache is None:
        # Each directory's pairs go to a file as soon as they are cached and come back memory-
        # mapped for the merge, so the peak is about one copy of the whole cache, not three.
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=args.out.parent, prefix=".reaction_pairs_") as spill:
            offsets, offset = [], 0
            for n, (path, size) in enumerate(zip(args.data, sizes, strict=True)):
                try:
                    part = collect_pairs(
                        model,
                        ShardDataset(path),
                        args.max_samples,
                        args.batch_size,
                        progress=not args.no_progress,
                    )
                except ValueError as exc:
                    print(f"pdpp-train reaction-head: error: {path}: {exc}", file=sys.stderr)
                    return 2
                torch.save(part, Path(spill) / f"{n}.pt")
                del part
                offsets.append(offset)  # distinct sample ids across directories
                offset += size
            caches = [
                torch.load(Path(spill) / f"{n}.pt", weights_only=False, mmap=True)
                for n in range(len(offsets))
            ]
            cache = merge_caches(caches, offsets)
            del caches
        if args.cache is not None:
            args.cache.parent.mkdir(parents=True, exist_ok=True)
            torch.save({"made_from": made_from, "cache": cache}, args.cache)
    cache_s = time.time() - t0
    print(
        f"[reaction-head] {cache.pairs} pairs ({cache.future.shape[0]} agent rows), "
        f"{cache.features.shape[0]} (sample, token, agent) rows cached in {cache_s:.0f} s"
    )
    t1 = time.time()

    def report(row: dict[str, float]) -> None:
        print(
            f"[reaction-head] epoch {row['epoch']:3d} loss {row['train_loss']:.4f} "
            f"training RE/RE0 {row['train_re_ratio']:.4f} "
            f"held-out RE/RE0 {row['val_re_ratio']:.4f} factual ADE {row['val_factual_ade']:.4f}",
            flush=True,
        )

    model, histories, averaged = train_reaction_heads(
        PDPP.from_checkpoint(payload), cache, cfg, args.hidden, progress=not args.no_progress, on_epoch=report
    )
    history = histories[0]
    train_s = time.time() - t1
    made_by = "pdpp-train reaction-head " + " ".join(shlex.quote(a) for a in argv)
    meta = {
        "made_by": made_by,
        "reaction_head_of": {"path": str(args.model), "made_by": payload["meta"].get("made_by")},
        "base_meta": payload["meta"],
        "reaction_head_train": asdict(cfg),
        "reaction_head_history": history,  # the first head's
        "reaction_head_best_epoch": model.meta["reaction_head_best_epochs"][0],
        "reaction_head_histories": histories,
        "reaction_head_best_epochs": model.meta["reaction_head_best_epochs"],
        "reaction_head_averaged_scores": averaged,
        "reaction_head_seconds": {"cache": round(cache_s, 1), "train": round(train_s, 1)},
        "reaction_head_pairs": cache.pairs,
        "reaction_head_data": [str(d) for d in args.data],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    model.save(args.out, kind="model", meta=meta)
    plot_history(histories, args.out.with_name(args.out.stem + "_reaction_curves.png"), averaged)
    best = averaged if averaged is not None else history[meta["reaction_head_best_epoch"]]
    kept = (
        "averaged heads"
        if averaged is not None
        else f"epoch {history[meta['reaction_head_best_epoch']]['epoch']}"
    )
    print(
        f"[reaction-head] wrote {args.out}: {kept} held-out RE/RE0 {best['val_re_ratio']:.4f} "
        f"(before {history[0]['val_re_ratio']:.4f}), factual ADE {best['val_factual_ade']:.4f} "
        f"(before {history[0]['val_factual_ade']:.4f})"
    )
    return 0
