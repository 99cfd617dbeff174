"""Build the shipped model ``models/pdpp_sim.pt`` from simulated data (``make model``).

Steps, each skipped when its output already exists (so an interrupted run continues):

1. simulate the training set (``--train-samples``, seed 1) and the held-out validation set
   (``--val-samples``, seed 2, K = 3 counterfactual goals per sample) into ``--work``;
2. Stage 1 (encoder + tokenizer), resumed from ``WORK/stage1.last.pt`` when present;
3. the safety-guided denoiser, pretrained on true joint futures with the Stage 1 encoder
   frozen (``--denoiser-epochs``; 0 skips it and ships a model without refinement);
4. Stage 2 (conditional joint predictor, tokenizer frozen), likewise resumed; with ``--ckd``
   the full ParkDiffusion++ objective (the L_GT consistency and collision terms, and
   counterfactual distillation from an EMA teacher refined by the denoiser), without it the
   supervised objective (the ablations' "+JS" row, which the shipped model is today);
5. copy the best Stage 2 checkpoint (weights, config, metadata, the denoiser; no optimiser
   state) and its curves to ``--out`` (default ``models/pdpp_sim.pt`` and
   ``models/pdpp_sim_curves.png``).

The epoch budget is a command-line choice (``--epochs1``, ``--epochs2``); the defaults
(6 + 6 epochs) train in about 10 minutes on an idle 2-core CPU, after about 7 minutes of
simulation. The paper trains 20 epochs per stage at lr 1e-4; a short budget uses a larger
learning rate (``--lr``) and says so in the checkpoint's metadata.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from pdpp_ros.config import to_dict
from pdpp_ros.model.checkpoint import load_checkpoint
from pdpp_ros.model.config import TrainConfig
from pdpp_ros.paths import PACKAGE_ROOT
from pdpp_ros.schema import ShardDataset, ShardError, read_manifest
from pdpp_ros.train.loop import last_path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m pdpp_ros.train.make_model", description=__doc__.split("\n")[0]
    )
    p.add_argument(
        "--work", default=str(PACKAGE_ROOT.parent / "data" / "make_model"), help="data + stage files"
    )
    p.add_argument("--out", default=str(PACKAGE_ROOT.parent / "models" / "pdpp_sim.pt"))
    p.add_argument("--train-samples", type=int, default=20000)
    p.add_argument("--val-samples", type=int, default=2000)
    p.add_argument("--train-seed", type=int, default=1)
    p.add_argument("--val-seed", type=int, default=2)
    p.add_argument("--val-counterfactuals", type=int, default=3)
    p.add_argument("--workers", type=int, default=2, help="simulator processes")
    p.add_argument("--epochs1", type=int, default=6, help="Stage 1 epochs (the paper: 20)")
    p.add_argument("--epochs2", type=int, default=6, help="Stage 2 epochs (the paper: 20)")
    p.add_argument(
        "--lr", type=float, default=1e-3, help="AdamW learning rate (the paper: 1e-4 for 20 epochs)"
    )
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--max-val-samples", type=int, default=1000, help="validation samples per epoch")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument(
        "--denoiser-epochs", type=int, default=4, help="denoiser pretraining epochs (0: no denoiser)"
    )
    p.add_argument(
        "--ckd",
        action="store_true",
        help="Stage 2 with SGD + counterfactual distillation (uses the denoiser)",
    )
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-progress", action="store_true")
    return p


def ensure_dataset(
    path: Path, samples: int, seed: int, counterfactuals: int, workers: int, progress: bool
) -> None:
    """Simulate into ``path`` unless a complete dataset with that many samples is already there."""
    from pdpp_ros.sim import write_dataset

    try:
        manifest = read_manifest(path)
        if manifest["samples"] == samples and manifest.get("meta", {}).get("seed") == seed:
            print(f"[make_model] {path}: {samples} samples already there, skipped")
            return
    except ShardError:
        pass
    if path.exists():
        shutil.rmtree(path)
    tmp = path.with_name(path.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    t0 = time.perf_counter()
    write_dataset(tmp, samples, seed, counterfactuals=counterfactuals, workers=workers, progress=progress)
    tmp.rename(path)  # only a finished dataset gets the final name
    print(
        f"[make_model] simulated {samples} samples (seed {seed}) into {path} "
        f"in {time.perf_counter() - t0:.0f} s"
    )


def ensure_denoiser(path: Path, stage1: Path, train, val, args: argparse.Namespace, progress: bool):
    """The denoiser at ``path``, pretrained on ``stage1``'s frozen encoder unless already there."""
    from pdpp_ros.train.denoiser import (
        DenoiserTrainConfig,
        load_denoiser,
        load_encoder,
        save_denoiser,
        train_denoiser,
    )

    if path.exists():
        print(f"[make_model] {path} already there, skipped")
        return load_denoiser(path)
    encoder, model_cfg = load_encoder(stage1)
    cfg = DenoiserTrainConfig(epochs=args.denoiser_epochs, batch_size=args.batch_size, seed=args.seed)
    den, history = train_denoiser(encoder, train, cfg, val, progress=progress)
    save_denoiser(path, den, model_cfg, {"train": to_dict(cfg), "history": history})
    return den


def _train_config(args: argparse.Namespace, epochs: int) -> TrainConfig:
    cfg = TrainConfig()
    cfg.optim.epochs = epochs
    cfg.optim.lr = args.lr
    cfg.optim.batch_size = args.batch_size
    cfg.seed = args.seed
    cfg.max_val_samples = args.max_val_samples
    return cfg


def _last_val(payload: dict, key: str) -> float:
    history = payload["meta"].get("history") or [{}]
    return float(history[-1].get(key, float("inf")))


def pick_best(stage2: Path, key: str = "val_min_ade") -> dict:
    """The Stage 2 checkpoint to ship: the kept best or the latest epoch, whichever has the lower
    validation ``key`` (a run whose best was chosen by another number still ships its best)."""
    best = load_checkpoint(stage2)
    last_file = last_path(stage2)
    if last_file.exists():
        last = load_checkpoint(last_file)
        if _last_val(last, key) < _last_val(best, key):
            print(f"[make_model] shipping the last epoch ({key} {_last_val(last, key):.3f} m) over {stage2}")
            return last
    return best


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.ckd and args.denoiser_epochs <= 0:
        build_parser().error("--ckd distils from a denoiser-refined teacher: give --denoiser-epochs > 0")
    from pdpp_ros.model.pdpp import PDPP
    from pdpp_ros.train.stage1 import Stage1Trainer
    from pdpp_ros.train.stage2 import Stage2Trainer, load_stage1_into

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    train_dir, val_dir = work / "sim_train", work / "sim_val"
    t_start = time.perf_counter()
    ensure_dataset(train_dir, args.train_samples, args.train_seed, 0, args.workers, progress)
    ensure_dataset(val_dir, args.val_samples, args.val_seed, args.val_counterfactuals, args.workers, progress)
    t_data = time.perf_counter() - t_start
    train, val = ShardDataset(train_dir), ShardDataset(val_dir)
    common_meta = {
        "made_by": "python -m pdpp_ros.train.make_model "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "train_seed": args.train_seed,
        "val_seed": args.val_seed,
        "val_counterfactuals": args.val_counterfactuals,
    }

    stage1 = work / "stage1.pt"
    cfg1 = _train_config(args, args.epochs1)
    cfg1.model.data = train.config
    t0 = time.perf_counter()
    Stage1Trainer(
        PDPP.from_config(cfg1.model),
        cfg1,
        train,
        stage1,
        val,
        args.device,
        resume=True,
        show_progress=progress,
        meta=common_meta,
    ).fit()
    t_stage1 = time.perf_counter() - t0

    denoiser = None
    t_denoiser = 0.0
    if args.denoiser_epochs > 0:
        t0 = time.perf_counter()
        denoiser = ensure_denoiser(work / "denoiser.pt", stage1, train, val, args, progress)
        t_denoiser = time.perf_counter() - t0

    stage2 = work / ("stage2_ckd.pt" if args.ckd else "stage2.pt")
    cfg2 = _train_config(args, args.epochs2)
    model = load_stage1_into(str(stage1))
    cfg2.model = model.config
    if args.ckd:  # the teacher's refinement; a supervised Stage 2 gets the denoiser at shipping
        model.attach_denoiser(denoiser, denoiser.config_dict())
    t0 = time.perf_counter()
    meta = {**common_meta, "tokenizer_checkpoint": str(stage1), "objective": "ckd" if args.ckd else "js"}
    trainer = Stage2Trainer(
        model, cfg2, train, stage2, val, args.device, resume=True, show_progress=progress, meta=meta
    )
    if args.ckd:
        from pdpp_ros.train.ckd import CKD, CKDConfig

        CKD(CKDConfig(seed=args.seed), denoiser).install(trainer)
    trainer.fit()
    t_stage2 = time.perf_counter() - t0

    # The shipped file: the best Stage 2 weights with Stage 1's history added to the metadata.
    best = pick_best(stage2)
    s1_meta = load_checkpoint(stage1)["meta"]
    shipped_meta = dict(best["meta"])
    shipped_meta["stage1"] = {
        k: s1_meta.get(k) for k in ("history", "epochs_done", "best_score", "train_config")
    }
    shipped_meta["shipped_by"] = common_meta["made_by"]  # ``made_by`` is the Stage 2 run's
    shipped_meta["timing_s_this_invocation"] = {
        "data": t_data,
        "stage1": t_stage1,
        "denoiser": t_denoiser,
        "stage2": t_stage2,
    }
    out = Path(args.out)
    shipped = PDPP.from_checkpoint(best)
    if denoiser is not None and shipped.denoiser is None:  # a supervised Stage 2 ran without it
        shipped.attach_denoiser(denoiser, denoiser.config_dict())
    shipped.save(out, meta=shipped_meta)
    curves1, curves2 = work / "stage1_curves.png", work / "stage2_curves.png"
    if curves2.exists():
        shutil.copyfile(curves2, out.with_name(out.stem + "_curves.png"))
    if curves1.exists():
        shutil.copyfile(curves1, out.with_name(out.stem + "_stage1_curves.png"))
    size_mb = out.stat().st_size / 1e6
    print(f"[make_model] wrote {out} ({size_mb:.1f} MB) in {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
