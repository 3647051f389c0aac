"""Load time of packed quantized artifacts against full-precision weights.

    .venv/bin/python benchmarks/bench_quant_load.py [--preset dinowm] [--repeat 5]

Writes fp32, fp16 and packed artifacts of a randomly initialised model into a temporary folder, then
times (best of --repeat interleaved rounds) `load_artifact` of each, and the model's own checkpoint loader on the fp32
checkpoint, and prints each time with its ratio to the fp32 baseline (ratio <= 1: no slower).
Also times quantize+pack (write) for reference. Figures only; nothing is asserted.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from mbq.model import build_model, load_checkpoint, save_checkpoint
from mbq.quant import load_artifact, resolve_variant, write_artifact


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="dinowm")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = leave the default)")
    ap.add_argument("--variants", default="uniform_int8,uniform_int4,uniform_int3,mixed_int6,uniform_int4_asym_g128,w8a8")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    t = time.perf_counter()
    model = build_model(args.preset, seed=0).eval()
    print(f"preset {args.preset}: {sum(v.numel() for v in model.state_dict().values()):,} values, "
          f"built in {time.perf_counter() - t:.1f} s, torch threads {torch.get_num_threads()}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        ck = save_checkpoint(model, root / "ckpt")
        loaders = {"fp32 artifact (baseline)": lambda: load_artifact(root / "fp32", model),
                   "fp32 checkpoint (load_checkpoint)": lambda: load_checkpoint(ck)}
        sizes = {"fp32 checkpoint (load_checkpoint)": (ck / "model.safetensors").stat().st_size}
        writes: dict[str, float | None] = {"fp32 checkpoint (load_checkpoint)": None}
        for name in ["fp32", "fp16", *[v for v in args.variants.split(",") if v]]:
            rv = resolve_variant(name, model)
            t = time.perf_counter()
            info = write_artifact(model, rv, root / name)
            label = "fp32 artifact (baseline)" if name == "fp32" else name
            writes[label] = time.perf_counter() - t
            sizes[label] = info.weights_bytes
            loaders.setdefault(label, lambda folder=root / name: load_artifact(folder, model))
        # interleaved rounds, best of each: the machine is shared, so drift hits every loader alike
        best = {k: float("inf") for k in loaders}
        for _ in range(args.repeat):
            for k, fn in loaders.items():
                best[k] = min(best[k], best_of(fn, 1))
        base = best["fp32 artifact (baseline)"]
        rows = [(k, sizes[k], writes[k], best[k]) for k in loaders]
    print(f"{'artifact':36s} {'file MiB':>9s} {'write s':>8s} {'load s':>8s} {'load / fp32':>11s}")
    for name, nbytes, wt, lt in rows:
        w = f"{wt:8.3f}" if wt is not None else " " * 8
        print(f"{name:36s} {nbytes / 2**20:9.2f} {w} {lt:8.3f} {lt / base:11.2f}")


if __name__ == "__main__":
    main()
