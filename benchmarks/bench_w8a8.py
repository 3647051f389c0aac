"""w8a8 against fp32, layer by layer, at the widths of wall-small and of the full-size model.

    .venv/bin/python benchmarks/bench_w8a8.py [--rows 2048] [--threads 0]

For each Linear shape: fp32 F.linear, and W8A8Linear split into its parts (per-token activation
quantization, the int8 product through torch._int_mm or the fallback, the float rescale), best of
several rounds in CPU microseconds, with the end-to-end ratio fp32 / w8a8 (> 1: w8a8 faster).
Shows where the int8 path wins (wide layers) and where quantizing activations costs more than the
product saves (narrow ones). Figures only; nothing is asserted.
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F

from mbq.quant.w8a8 import INT_MM_CPU, W8A8Linear, int8_matmul, quantize_activations

SHAPES = {
    "wall-small to_qkv": (68, 192), "wall-small to_out": (64, 68), "wall-small fc1": (68, 272),
    "wall-small fc2": (272, 68), "dinowm to_qkv": (404, 3072), "dinowm to_out": (1024, 404),
    "dinowm fc1": (404, 2048), "dinowm fc2": (2048, 404),
}


def cpu_us(fn, rounds: int = 5, calls: int = 10) -> float:
    fn()
    best = float("inf")
    for _ in range(rounds):
        c = time.process_time()
        for _ in range(calls):
            fn()
        best = min(best, (time.process_time() - c) / calls)
    return best * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=2048)
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, int8 product: "
          f"{'torch._int_mm' if INT_MM_CPU else 'exact float fallback'}; {args.rows} rows")
    print(f"{'layer':22s} {'fp32 us':>9s} {'quant x':>8s} {'int8 mm':>8s} {'rescale':>8s} {'w8a8 us':>9s} {'fp32/w8a8':>9s}")
    g = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        for name, (i, o) in SHAPES.items():
            lin = torch.nn.Linear(i, o)
            q = W8A8Linear.from_linear(lin)
            x = torch.randn(args.rows, i, generator=g)
            t_fp = cpu_us(lambda: F.linear(x, lin.weight, lin.bias))
            codes, sx = quantize_activations(x)
            acc = int8_matmul(codes, q.weight_t)
            t_q = cpu_us(lambda: quantize_activations(x))
            t_mm = cpu_us(lambda: int8_matmul(codes, q.weight_t))
            t_rs = cpu_us(lambda: torch.addcmul(q.bias, acc.float().mul_(q.weight_scale), sx))
            t_w8 = cpu_us(lambda: q(x))
            print(f"{name:22s} {t_fp:9.0f} {t_q:8.0f} {t_mm:8.0f} {t_rs:8.0f} {t_w8:9.0f} {t_fp / t_w8:9.2f}")


if __name__ == "__main__":
    main()
