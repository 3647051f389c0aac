"""PushT world models side by side on trajectories none of them trained on (issue 21's model choice).

    .venv/bin/python benchmarks/pusht_heldout.py MODEL [MODEL ...] [--episodes 400] [--seed 7] [--steps 6]
        [--threads N] [--json out.json]

Each MODEL is 'pusht' (the shipped PushT model) or a checkpoint folder. One fresh dataset of `mbq data
pusht`'s generator (its seed differs from every preset's data seed, 0) is drawn and every model rolls out
its true actions open loop from each trajectory's first frame (mbq.model.train.rollout_error, the
held-out table `mbq train` prints): visual and proprio MSE and the agent's position error after each
model step, and the stand-still baseline. Each model's own encoder encodes the real frames, so the
visual MSE is also shown relative to that model's stand-still MSE (the ratio compares models whose
encoders differ). Figures only: nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from mbq.commands.common import check_writable_file
from mbq.env.pusht_data import generate_dataset
from mbq.errors import InputError
from mbq.model import load_model
from mbq.model.train import Trajectories, rollout_error


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", help="'pusht' or checkpoint folders")
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--seed", type=int, default=7, help="data seed (the presets train on seed 0)")
    ap.add_argument("--steps", type=int, default=6, help="model steps of open-loop rollout")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.seed == 0:
        ap.error("--seed 0 is the presets' training data; pick another")
    if args.json:
        try:
            check_writable_file(Path(args.json), "--json")
        except InputError as e:
            raise SystemExit(f"error: {e}") from None
    t0 = time.perf_counter()
    models = [(ref, load_model(ref)) for ref in args.models]
    sizes = {m.config.img_size for _, m in models}
    if len(sizes) != 1 or any(m.config.task != "pusht" for _, m in models):
        ap.error("every model must be a PushT model with the same image size")
    ds = generate_dataset(args.episodes, args.steps * 5, args.seed, img_size=sizes.pop(), workers=os.cpu_count() or 1)
    data = Trajectories.from_pusht_dataset(ds)
    print(f"{args.episodes} fresh trajectories of {args.steps * 5} steps (seed {args.seed}), drawn in {time.perf_counter() - t0:.0f} s")
    out = {"episodes": args.episodes, "seed": args.seed, "dataset_hash": ds.content_hash, "models": {}}
    for ref, model in models:
        with torch.no_grad():
            r = rollout_error(model, data, args.steps)
        ratio = [round(v / s, 3) for v, s in zip(r["visual_mse"], r["still_visual_mse"])]
        out["models"][ref] = {"weight_hash": model.info.get("weight_hash", ""), **r, "visual_vs_still": ratio}
        print(f"\n{ref} ({model.info.get('weight_hash', '')[:12]})")
        print("step  visual MSE  stand-still  ratio  proprio MSE  position px  stand-still px")
        for k in range(len(ratio)):
            print(
                f"{k + 1:>4}  {r['visual_mse'][k]:>10.4f}  {r['still_visual_mse'][k]:>11.4f}  {ratio[k]:>5.2f}  "
                f"{r['proprio_mse'][k]:>11.5f}  {r['pos_err_px'][k]:>11.2f}  {r['still_pos_err_px'][k]:>14.2f}"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
