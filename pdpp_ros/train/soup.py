"""``pdpp-train soup``: the uniform weight average of Stage 2 runs that started from one model.

Warm restarts of Stage 2 from the same checkpoint (``make_model --init-from``) end in nearby
minima; the mean of their weights (a "model soup", Wortsman et al. 2022) is often better than
each of them, at no inference cost. Only what Stage 2 trains is averaged
(:meth:`PDPP.stage2_modules`: the predictor, and the scene encoder where it is not shared);
everything else (the shared encoder, the tokenizer, the denoiser) must be identical in every
ingredient, as it is for runs from one start, since the predictor was trained on those
features and tokens. The ingredients must have one architecture (the same weights' names and
shapes). The result carries the first ingredient's config and denoiser and records its
ingredients in ``meta``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from pdpp_ros.model.checkpoint import CheckpointError, load_checkpoint
from pdpp_ros.model.pdpp import PDPP


def average_models(paths: list[Path]) -> tuple[PDPP, list[dict]]:
    """The uniform average of the Stage 2 weights of the checkpoints at ``paths`` (>= 2), and
    each checkpoint's ``meta``."""
    if len(paths) < 2:
        raise ValueError("a soup needs at least two checkpoints")
    payloads = [load_checkpoint(p) for p in paths]
    models = [PDPP.from_checkpoint(payload) for payload in payloads]
    soup = models[0]
    trained = {f"{name}.{key}" for name, mod in soup.stage2_modules().items() for key in mod.state_dict()}
    base = soup.state_dict()
    sums = {k: v.double().clone() for k, v in base.items() if k in trained and v.is_floating_point()}
    for path, model in zip(paths[1:], models[1:], strict=True):
        state = model.state_dict()
        if set(state) != set(base) or any(state[k].shape != base[k].shape for k in base):
            raise ValueError(f"{path}: another architecture than {paths[0]} (weight names or shapes differ)")
        for key, value in state.items():
            if key in sums:
                sums[key] += value.double()
            elif not torch.equal(value, base[key]):
                raise ValueError(
                    f"{path}: {key} differs from {paths[0]}'s; only what Stage 2 trains may differ "
                    "(runs from one start share the encoder, tokenizer and denoiser)"
                )
    merged = dict(base)
    merged.update({k: (s / len(models)).to(base[k].dtype) for k, s in sums.items()})
    soup.load_state_dict(merged)
    return soup, [payload["meta"] for payload in payloads]


def soup_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pdpp-train soup",
        description="Average the Stage 2 weights of checkpoints trained from one start (a model soup).",
    )
    p.add_argument("models", nargs="+", type=Path, help="two or more checkpoints of one architecture")
    p.add_argument("--out", type=Path, required=True, help="where the averaged model is written")
    return p


def soup_main(argv: list[str]) -> int:
    args = soup_parser().parse_args(argv)
    try:
        soup, metas = average_models(args.models)
    except (CheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"pdpp-train soup: error: {exc}", file=sys.stderr)
        return 2
    made_by = "pdpp-train soup " + " ".join(str(m) for m in args.models) + f" --out {args.out}"
    ingredients = [
        {"path": str(m), "made_by": meta.get("made_by")} for m, meta in zip(args.models, metas, strict=True)
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    soup.save(args.out, kind="model", meta={"soup_of": ingredients, "made_by": made_by})
    print(f"[soup] wrote {args.out}: the mean of {len(args.models)} models' Stage 2 weights")
    return 0
