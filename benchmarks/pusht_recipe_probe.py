"""Small-scale probes of the pusht-small recipe (issue 21), to be judged by pusht_queries.py and pusht_heldout.py.

    .venv/bin/python benchmarks/pusht_recipe_probe.py --out DIR [--episodes 2000] [--pred-lr 1e-3] [--threads 1]
        [--pred-epochs E] [--tune-epochs E] [--tune-lr R]
        [--pred-depth D] [--pred-heads H] [--pred-dim-head K] [--pred-mlp M]
    .venv/bin/python benchmarks/pusht_recipe_probe.py --out DIR --continue-from MODEL --tune-epochs 2
        [--episodes 2000] [--tune-lr 3e-4] [--threads 2]

The first form trains the preset's whole recipe (`mbq.model.train.train_world_model`) on `--episodes`
trajectories of the preset's data seed instead of 8,000, with the predictor's learning rate, the
one-step pass's epochs and the multi-step pass's epochs and rate (`--pred-epochs`, `--tune-epochs`,
`--tune-lr`) where given, and with `--pred-*` its shape (depth, attention heads and their width, MLP
width; the token width is the encoder's plus the proprio and action embeddings', so it stays),
replaced: a recipe change measured in a fraction of a full run's 40 minutes. Two probes with the
same `--episodes` share their encoder (the split and the encoder's batches come from the same seeded
generator), so their latent figures compare. The second form continues MODEL's predictor with
`--tune-epochs` more epochs of the multi-step pass (the preset's tune_steps) on `--episodes` fresh
trajectories (data seed 11, which no preset trains on), keeping its encoder and statistics. Either
writes a checkpoint folder (not a shipped model: no train command is recorded). Figures only.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import torch

from mbq.commands.common import check_writable_dir
from mbq.errors import InputError, MbqError
from mbq.model import get_preset, load_model, save_checkpoint
from mbq.model.train import (
    TRAIN_PRESETS, PushTDataSpec, Trajectories, _Cached, _encode_all, _train_predictor, generate_data,
    train_world_model,
)

PRESET = "pusht-small"
FRESH_SEED = 11


def _continue(model, episodes: int, epochs: float, lr: float, workers: int):
    tc = TRAIN_PRESETS[PRESET]
    data = Trajectories.from_pusht_dataset(
        generate_data(PushTDataSpec(episodes=episodes, length=tc.data.length, seed=FRESH_SEED), model.img_size, workers=workers)
    )
    for p in model.encoder.parameters():
        p.requires_grad_(False)
    n_val = max(1, episodes // 20)
    tr, va = data.subset(torch.arange(n_val, episodes)), data.subset(torch.arange(n_val))
    quiet = lambda *a: None  # noqa: E731
    train_c = _Cached(model, tr, _encode_all(model, tr.images, quiet))
    val_c = _Cached(model, va, _encode_all(model, va.images, quiet))
    tune = replace(tc, pred_epochs=epochs, pred_lr=lr, rollout_steps=tc.tune_steps, warmup_frac=0.02)
    metrics = _train_predictor(model, train_c, val_c, tune, torch.Generator().manual_seed(5), quiet, "tune")
    for p in model.parameters():
        p.requires_grad_(True)
    model.eval()
    return model, data.content_hash, {"probe": f"continued {model.info.get('weight_hash', '')[:12]}", **metrics}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="checkpoint folder to write")
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--pred-lr", type=float, default=None, help="predictor learning rate (default: the preset's)")
    ap.add_argument("--pred-epochs", type=float, default=None, help="epochs of the one-step pass (default: the preset's)")
    ap.add_argument("--continue-from", default=None, help="a PushT model whose predictor to continue")
    ap.add_argument("--tune-epochs", type=float, default=None,
                    help="epochs of the multi-step pass (default: 2 with --continue-from, else the preset's)")
    ap.add_argument("--tune-lr", type=float, default=None, help="default: the preset's tune_lr")
    ap.add_argument("--threads", type=int, default=1)
    shape_flags = {"depth": "--pred-depth", "heads": "--pred-heads", "dim_head": "--pred-dim-head", "mlp_dim": "--pred-mlp"}
    for field, flag in shape_flags.items():
        ap.add_argument(flag, dest=field, type=int, default=None, help=f"the predictor's {field} (default: the preset's)")
    args = ap.parse_args()
    try:
        shape = {f: getattr(args, f) for f in shape_flags if getattr(args, f) is not None}
        if shape and args.continue_from:
            raise InputError("--pred-depth/--pred-heads/--pred-dim-head/--pred-mlp build a new model: not with --continue-from")
        cfg = get_preset(PRESET)
        cfg = replace(cfg, predictor=replace(cfg.predictor, **shape)) if shape else cfg
        if args.tune_epochs is None:
            args.tune_epochs = 2.0 if args.continue_from else TRAIN_PRESETS[PRESET].tune_epochs
        if args.episodes < 20 or args.threads < 1 or args.tune_epochs <= 0:
            raise InputError("need --episodes >= 20, --threads >= 1 and --tune-epochs > 0")
        if args.pred_epochs is not None and args.continue_from:
            raise InputError("--pred-epochs sets the one-step pass of a new model: not with --continue-from")
        for name in ("pred_lr", "pred_epochs", "tune_lr"):
            v = getattr(args, name)
            if v is not None and not v > 0:
                raise InputError(f"--{name.replace('_', '-')} must be > 0")
        check_writable_dir(Path(args.out), "--out")
        start = load_model(args.continue_from) if args.continue_from else None
        if start is not None and start.config.task != "pusht":
            raise InputError(f"--continue-from {args.continue_from} is not a PushT model")
    except MbqError as e:
        raise SystemExit(f"error: {e}") from None
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    tc = TRAIN_PRESETS[PRESET]
    if start is not None:
        model, data_hash, metrics = _continue(
            start, args.episodes, args.tune_epochs, args.tune_lr or tc.tune_lr, args.threads
        )
    else:
        tc = replace(
            tc, data=replace(tc.data, episodes=args.episodes), pred_lr=args.pred_lr or tc.pred_lr,
            pred_epochs=args.pred_epochs or tc.pred_epochs, tune_lr=args.tune_lr or tc.tune_lr,
            tune_epochs=args.tune_epochs,
        )
        data = Trajectories.from_pusht_dataset(generate_data(tc.data, 64, workers=args.threads))
        p = cfg.predictor
        print(f"predictor: depth {p.depth}, {p.heads} heads of {p.dim_head}, MLP {p.mlp_dim}; lr {tc.pred_lr:g}, "
              f"{tc.pred_epochs:g} epochs; 5-step pass {tc.tune_epochs:g} epochs at lr {tc.tune_lr:g}")
        r = train_world_model(cfg, data, config=tc, seed=0)
        model, data_hash, metrics = r.model, r.dataset_hash, r.metrics
        roll = metrics["rollout"]
        print(f"held out: one-step loss {metrics['predictor_val_loss']:.5f}; agent error after each model step (px) "
              + ", ".join(f"{v:.2f}" for v in roll["pos_err_px"]) + "; visual MSE / standing still "
              + ", ".join(f"{v / s:.2f}" for v, s in zip(roll["visual_mse"], roll["still_visual_mse"])))
    save_checkpoint(model, args.out, seed=0, dataset_hash=data_hash, metrics=metrics)
    print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
