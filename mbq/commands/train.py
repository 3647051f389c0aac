"""`mbq train`, `mbq models show` and `mbq models inspect`: train a world model; show a checkpoint's
configuration and sizes; measure what its encoder blocks and its groups' bits do."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.progress import BarColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from mbq.commands.common import DeviceOption, console, load_model_ref, make_progress

_PHASES = {
    "data": "generating data",
    "encoder": "encoder (self-supervised)",
    "encode": "encoding frames",
    "predictor": "predictor + decoder",
    "tune": "predictor on multi-step rollouts",
    "eval": "held-out rollout",
}


def train(
    preset: Annotated[str, typer.Option("--preset", "-p", help="Model preset: tiny, wall-dino (the shipped default's), wall-small (the previous default's), dinowm; PushT: pusht-small (the shipped 'pusht' model's), pusht-tiny.")] = "wall-dino",
    data: Annotated[
        Optional[Path],
        typer.Option("--data", dir_okay=False, help="Dataset file ('mbq data wall', or 'mbq data pusht' for a PushT preset); generated and written here if missing."),
    ] = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", file_okay=False, help="Checkpoint folder to write.")] = None,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of initialisation, split, batches and masks.")] = 0,
    epochs: Annotated[
        Optional[float], typer.Option("--epochs", min=0.01, help="Predictor epochs of the one-step pass (default: the preset's; a preset's multi-step pass follows).")
    ] = None,
    threads: Annotated[
        Optional[int], typer.Option("--threads", min=1, help="torch CPU threads (default: torch's choice); generated PushT frames render in as many processes.")
    ] = None,
    device: DeviceOption = "auto",
) -> None:
    """Train a world model: self-supervised encoder, then predictor and decoder on frozen latents.

    The weights are bit-reproducible on one CPU type; on a GPU (--device) the batches and masks are the
    same draws, but the weights are another run's (the device is recorded in the checkpoint)."""
    import dataclasses

    import torch

    from mbq.model import get_preset, save_checkpoint
    from mbq.model.train import (
        TRAIN_PRESETS, TrainConfig, generate_data, train_world_model, training_trajectories,
    )

    from mbq.device import resolve_device

    dev = resolve_device(device)
    cfg = get_preset(preset)
    tc = TRAIN_PRESETS.get(cfg.name, TrainConfig())
    if epochs is not None:
        tc = dataclasses.replace(tc, pred_epochs=float(epochs))
    if threads is not None:
        torch.set_num_threads(threads)
    out = out or Path("runs") / f"{cfg.name}-seed{seed}"
    from mbq.commands.common import check_writable_dir

    check_writable_dir(out)
    t0 = time.perf_counter()
    with make_progress(
        TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
        TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(), console=console,
    ) as bar:
        tasks: dict[str, int] = {}

        def progress(phase: str, done: int, total: int, metrics: dict[str, float]) -> None:
            if phase not in tasks:
                tasks[phase] = bar.add_task(_PHASES.get(phase, phase), total=total, info="")
            info = "  ".join(f"{k} {v:.4f}" for k, v in metrics.items())
            bar.update(tasks[phase], completed=done, total=total, info=info)

        if cfg.task == "pusht":
            from mbq.env.pusht_data import load_dataset, save_dataset
        else:
            from mbq.env.data import load_dataset, save_dataset

        if data is not None and data.exists():
            ds = load_dataset(data)
        else:
            # PushT frames render in one process per torch thread (the same data for any number).
            ds = generate_data(tc.data, cfg.img_size, progress, workers=torch.get_num_threads())
            if data is not None:
                save_dataset(ds, data)
        trajectories = training_trajectories(tc.data, cfg.img_size, base=ds)
        result = train_world_model(cfg, trajectories, config=tc, seed=seed, progress=progress, device=dev)
    command = _command(preset, data, out, seed, epochs, threads) + ("" if dev.type == "cpu" else f" --device {dev}")
    folder = save_checkpoint(
        result.model.to("cpu"), out, seed=seed, dataset_hash=result.dataset_hash, metrics=result.metrics,
        extra={"name": cfg.name, "train_command": command, **({} if dev.type == "cpu" else {"train_device": str(dev)})},
    )
    _print_rollout(result.metrics.get("rollout", {}))
    m = result.metrics
    console.print(
        f"predictor val loss {m.get('predictor_val_loss', float('nan')):.5f}, "
        f"encoder val loss {m.get('encoder_val_loss', float('nan')):.5f}"
    )
    console.print(f"wrote {folder}  (weights sha256 {result.model.info['weight_hash'][:16]}...)")
    console.print(f"training took {result.wall_time_s:.0f} s ({time.perf_counter() - t0:.0f} s with data)")


def _command(preset: str, data: Path | None, out: Path, seed: int, epochs: float | None, threads: int | None) -> str:
    parts = ["mbq train", f"--preset {preset}", f"--seed {seed}", f"--out {out}"]
    if threads is not None:
        parts.append(f"--threads {threads}")
    if data is not None:
        parts.append(f"--data {data}")
    if epochs is not None:
        parts.append(f"--epochs {epochs:g}")
    return " ".join(parts)


def _print_rollout(r: dict) -> None:
    if not r:
        return
    t = Table(title="open-loop rollout on held-out trajectories (model steps of 5 env steps)")
    t.add_column("step", justify="right")
    for c in ("visual MSE", "stand-still visual MSE", "proprio MSE", "position error px", "stand-still px"):
        t.add_column(c, justify="right")
    for k in range(len(r["visual_mse"])):
        t.add_row(
            str(k + 1), f"{r['visual_mse'][k]:.4f}", f"{r['still_visual_mse'][k]:.4f}", f"{r['proprio_mse'][k]:.4f}",
            f"{r['pos_err_px'][k]:.2f}", f"{r['still_pos_err_px'][k]:.2f}",
        )
    console.print(t)


models_app = typer.Typer(help="World-model checkpoints.", no_args_is_help=True)


@models_app.command("show")
def show(
    ref: Annotated[str, typer.Argument(help="'default' (the shipped Wall model), 'pusht' (the shipped PushT model), a checkpoint folder or model.json, or a preset name.")] = "default",
    as_json: Annotated[bool, typer.Option("--json", help="Print the sidecar metadata as JSON.")] = False,
) -> None:
    """Show a model's configuration, parameter counts per group, and weight hash."""
    from mbq.model import param_counts

    choice = load_model_ref(ref, allow_preset=True)
    model, label = choice.model, choice.label
    info = model.info
    if as_json:
        console.print_json(json.dumps(info or {"config": model.config.to_dict()}))
        return
    cfg = model.config
    e, p = cfg.encoder, cfg.predictor
    console.print(f"[bold]{label}[/bold]  ({cfg.name})")
    console.print(
        f"encoder  ViT {e.depth} blocks, dim {e.dim}, {e.heads} heads, MLP {e.mlp_dim}, patch {e.patch_size} at "
        f"{e.img_size} px ({e.num_patches} patches)"
    )
    console.print(
        f"predictor depth {p.depth}, width {cfg.token_dim} ({cfg.visual_dim} + {cfg.proprio_emb_dim} + "
        f"{cfg.action_emb_dim}), {p.heads} x {p.dim_head} heads, MLP {p.mlp_dim}, num_hist {cfg.num_hist}"
    )
    console.print(f"decoder  {cfg.decoder.kind if cfg.decoder else 'none'}; frameskip {cfg.frameskip}")
    t = Table()
    for c in ("group", "parameters", "Linear weights", "state-dict values"):
        t.add_column(c, justify="right" if c != "group" else "left")
    counts = param_counts(model)
    for g, c in counts.items():
        t.add_row(g, f"{c['params']:,}", f"{c['linear']:,}", f"{c['values']:,}")
    t.add_row(
        "total", *(f"{sum(c[k] for c in counts.values()):,}" for k in ("params", "linear", "values")), style="bold"
    )
    console.print(t)
    if info:
        console.print(f"weight hash {info.get('weight_hash')}")
        console.print(f"seed {info.get('seed')}, dataset {str(info.get('dataset_hash'))[:16]}, code {info.get('code_version')}")
        if info.get("train_command"):
            console.print(f"made by: {info['train_command']}")
        wall = (info.get("metrics") or {}).get("wall_time_s")
        if wall is not None:
            console.print(f"training took {wall:.0f} s")


@models_app.command("inspect")
def inspect(
    ref: Annotated[str, typer.Argument(help="'default' (the shipped Wall model), 'pusht' (the shipped PushT model), or a checkpoint folder or model.json.")] = "default",
    as_json: Annotated[bool, typer.Option("--json", help="Print the measurements as JSON.")] = False,
    figure: Annotated[
        Optional[Path], typer.Option("--figure", dir_okay=False, help="Also write the error-vs-bits figure here (.png or .pdf).")
    ] = None,
    episodes: Annotated[int, typer.Option("--episodes", min=2, max=4096, help="Task trajectories measured (seeded random walks in the task's layout).")] = 64,
    steps: Annotated[int, typer.Option("--steps", min=1, max=20, help="Model steps of the k-step prediction.")] = 5,
) -> None:
    """Measure what the encoder's blocks and each group's bits do on the task's frames.

    Prints the share of the encoder's output its blocks make (against the patch + position
    embedding) and, per group quantized alone with the study's RTN at 8/6/4/3/2 bits, the relative
    error of the visual latents and of the predictor's 1-step and k-step predictions.
    """
    from mbq.model.inspect import inspect_model, task_trajectories

    if figure is not None:  # before the model is loaded and measured
        from mbq.commands.common import check_writable_file
        from mbq.errors import InputError

        if figure.suffix.lower() not in (".png", ".pdf"):
            raise InputError(f"--figure must end in .png or .pdf, not {figure.name!r}")
        check_writable_file(figure, "--figure")
    model = load_model_ref(ref).model
    images, proprio, actions = task_trajectories(model.config.img_size, episodes, steps, model.frameskip,
                                                 task=model.config.task)
    r = inspect_model(model, images, proprio, actions)
    if figure is not None:
        from mbq.report.inspect_figure import inspect_figure

        figure.parent.mkdir(parents=True, exist_ok=True)
        inspect_figure([r], [ref]).savefig(figure, dpi=200)
    if as_json:
        typer.echo(json.dumps({"model": ref, **r.to_dict(), "episodes": episodes}, indent=2))
        return
    b = r.block_share
    console.print(f"[bold]{ref}[/bold]  ({r.name}, weights {r.weight_hash[:12]}); {episodes} task trajectories, {b.frames} frames")
    console.print(
        f"encoder blocks' share of its output: {b.share:.3f}  (mean |blocks| {b.blocks_norm:.3f} vs "
        f"|embedding| {b.embed_norm:.3f} per token); skipping the blocks moves the output by {100 * b.displacement:.1f} %"
    )
    t = Table(title="relative latent error under RTN (per output channel, symmetric), one group quantized")
    t.add_column("bits", justify="right")
    for c in ("encoder: latents", f"encoder: {r.k}-step pred.", "predictor: 1-step", f"predictor: {r.k}-step"):
        t.add_column(c, justify="right")
    for bits in r.bits:
        t.add_row(str(bits), *(f"{100 * getattr(r, k)[bits]:.3f} %" for k in
                               ("encoder_latent", "encoder_rollout", "predictor_1step", "predictor_kstep")))
    console.print(t)
    if figure is not None:
        console.print(f"wrote {figure}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the root app."""
    app.command("train")(train)
    app.add_typer(models_app, name="models")
