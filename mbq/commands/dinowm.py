"""`mbq import dinowm`: bring a real DINO-WM checkpoint into mbq (thin CLI over mbq.ingest.dinowm)."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from mbq.commands.common import DEFAULT_DB, DbOption, console
from mbq.errors import InputError

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


def mbq_home() -> Path:
    """MBQ_HOME, or ~/.mbq."""
    env = os.environ.get("MBQ_HOME")
    return Path(env) if env else Path.home() / ".mbq"


def _default_name(run_dir: Path) -> str:
    base = re.sub(r"[^A-Za-z0-9._-]+", "-", run_dir.resolve().name).strip("-.") or "run"
    return f"dinowm-{base}"[:64]


def dinowm(
    run_dir: Annotated[
        Path,
        typer.Argument(
            exists=True, file_okay=False, metavar="RUN_DIR",
            help="A DINO-WM run folder: hydra.yaml and checkpoints/model_latest.pth.",
        ),
    ],
    dinov2: Annotated[
        Path,
        typer.Option(
            "--dinov2", exists=True, dir_okay=False, readable=True,
            help="DINOv2 ViT-S/14 weights: a plain state dict .pth (e.g. dinov2_vits14_pretrain.pth) or .safetensors.",
        ),
    ],
    stats: Annotated[
        Path | None,
        typer.Option(
            "--stats", exists=True, dir_okay=False, readable=True,
            help="JSON file with action_mean, action_std, proprio_mean, proprio_std (lists, one number per raw dimension).",
        ),
    ] = None,
    dataset: Annotated[
        Path | None,
        typer.Option(
            "--dataset", exists=True, file_okay=False,
            help="The run's training data folder (states.pth, actions.pth); the statistics are computed from it.",
        ),
    ] = None,
    name: Annotated[
        str | None, typer.Option("--name", help="Model name (default: dinowm-<run folder name>).")
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", file_okay=False, help="Checkpoint folder (default: <MBQ_HOME or ~/.mbq>/models/<name>/)."),
    ] = None,
    device: Annotated[
        str, typer.Option("--device", envvar="MBQ_DEVICE",
                          help="Where the final check (encode + one predicted step) runs: auto, cpu, cuda, cuda:N or mps.")
    ] = "auto",
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing checkpoint in the output folder.")] = False,
    drop_class: Annotated[
        list[str] | None,
        typer.Option(
            "--drop-class", metavar="PKG.MODULE.CLASS",
            help="Admit one more optimiser/accelerate class as an inert dropped object (repeatable), "
            "for accelerate versions mbq does not list. Its code never runs.",
        ),
    ] = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Import a DINO-WM run as an mbq model (safetensors + JSON), reading its pickles without running them.

    The checkpoint's whole pickled modules are read by a restricted unpickler that admits only DINO-WM's classes and tensor storage; anything else is refused. Normalisation statistics, which the checkpoint lacks, come from --stats or --dataset. The model is recorded in the registry under --name, so `mbq plan --model NAME` finds it.
    """
    from mbq.ingest import dinowm as ing

    if stats is not None and dataset is not None:
        raise InputError("give either --stats or --dataset, not both")
    model_name = name or _default_name(run_dir)
    if not _NAME.match(model_name):
        raise InputError(
            f"model name {model_name!r} is not allowed; use letters, digits, '.', '_' and '-' (at most 64)"
        )
    folder = out if out is not None else mbq_home() / "models" / model_name
    from mbq.commands.common import check_writable_dir

    check_writable_dir(folder)
    if (folder / "model.json").exists() and not force:
        raise InputError(f"{folder} already holds a checkpoint; pass --force to overwrite it, or choose --name/--out")
    for cls in drop_class or []:
        if not re.fullmatch(r"[A-Za-z_][\w]*(\.[A-Za-z_]\w*)+", cls):
            raise InputError(f"--drop-class {cls!r} is not a class path like accelerate.state.SomeState")
    stats_values, stats_source = None, None
    if stats is not None:
        stats_values, stats_source = ing.stats_from_file(stats), f"file {stats.resolve()} (sha256 {ing.sha256_file(stats)})"
    elif dataset is not None:
        stats_values, stats_source = ing.stats_from_dataset(dataset), f"computed from dataset {dataset.resolve()}"

    with console.status("importing") as status:
        result = ing.import_dinowm(
            run_dir, dinov2, folder, stats=stats_values, stats_source=stats_source, name=model_name,
            device=device, extra_dropped=tuple(drop_class or ()), progress=lambda m: status.update(m),
        )

    from mbq.db import open_registry
    from mbq.errors import RegistryError

    try:
        reg = open_registry(db)
        try:
            reg.upsert_model(model_name, result.weight_hash, path=str(result.folder.resolve()), config=result.config.to_dict())
        finally:
            reg.close()
    except RegistryError as e:
        raise RegistryError(f"the model was written to {result.folder}, but recording it in {db} failed: {e}") from e

    prov = result.meta.get("provenance", {})
    cfg = result.config
    table = Table(title=f"imported {model_name}", show_header=True)
    table.add_column("group")
    table.add_column("state-dict values", justify="right")
    table.add_column("Linear weights", justify="right")
    for g, c in result.param_counts.items():
        if c["values"]:
            table.add_row(g, f"{c['values']:,}", f"{c['linear']:,}")
    console.print(table)
    console.print(
        f"encoder {cfg.encoder.img_size} px, {cfg.num_patches} patches x {cfg.visual_dim}; predictor width "
        f"{cfg.token_dim}, depth {cfg.predictor.depth}, num_hist {cfg.num_hist}; frameskip {cfg.frameskip}; "
        f"world {cfg.task}"
    )
    console.print(f"epoch {prov.get('epoch')}; dropped: {', '.join(prov.get('dropped', [])) or 'nothing'}")
    for note in prov.get("notes", []):
        console.print(f"note: {note}")
    console.print(f"check on {result.check['device']}: encode + one step in {result.check['encode_and_step_s']:.2f} s")
    console.print(f"weight hash {result.weight_hash}")
    console.print(f"written to {result.folder}")
    console.print(f"recorded in {db} as '{model_name}': use --model {model_name} (or --model {result.folder})")


def register(app: typer.Typer) -> None:
    """Add `mbq import dinowm` to the `import` sub-app (created by mbq.commands.imports)."""
    from mbq.commands.imports import import_app

    import_app.command("dinowm")(dinowm)
