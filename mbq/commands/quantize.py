"""`mbq quantize` and `mbq variants`: resolve a variant, write its packed artifact, show sizes."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer
from rich import box
from rich.table import Table

from mbq.commands.common import (DEFAULT_DB, DbOption, DeviceOption, JsonFlag, check_variant_name, check_writable_dir,
                                 console, emit_json, load_model_ref, pick_device)
from mbq.errors import ConfigError

if TYPE_CHECKING:
    from mbq.model.resolve import ModelChoice

ModelRef = Annotated[
    str,
    typer.Option(
        "--model",
        "-m",
        envvar="MBQ_MODEL",
        help="'default' (the shipped model), a model name in the registry, or a checkpoint path; for sizes "
        "and --list-layers also a preset name such as 'dinowm' (built on the meta device, no weights).",
    ),
]


SizeModelRef = Annotated[
    str,
    typer.Option(
        "--model",
        "-m",
        envvar="MBQ_MODEL",
        help="'default' (the shipped model), a model name in the registry, a checkpoint path, or a preset name "
        "such as 'dinowm' (built on the meta device, no weights: sizes only).",
    ),
]


def _load(ref: str, *, allow_preset: bool, db: Path = DEFAULT_DB):
    """--model as (nn.Module, label): the one rule of `mbq.model.resolve`, registry names included."""
    choice = load_model_ref(ref, db, allow_preset=allow_preset)
    return choice.model, choice.label


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)[:60] or "variant"


def _bits_label(b: int) -> str:
    return "fp32" if b == 32 else "fp16" if b == 16 else f"int{b}"


def _group_label(rv, group: str) -> str:
    widths = set(rv.layers_by_group().get(group, {}).values())
    return _bits_label(widths.pop()) if len(widths) == 1 else "mixed" if widths else "-"


def _size_table(rep, title: str) -> Table:
    """Per group: paper-convention MiB and the bytes its tensors take in the artifact file."""
    t = Table(title=title)
    t.add_column("group")
    t.add_column("paper MiB", justify="right")
    t.add_column("bytes in file", justify="right")
    t.add_column("values", justify="right")
    t.add_column("int layers", justify="right")
    for g, s in rep.groups.items():
        t.add_row(g, f"{s.paper_mib:.3f}", f"{s.payload_bytes:,}", f"{s.numel:,}", str(s.n_quantized))
    total = rep.payload_bytes
    if rep.disk_bytes is not None:
        t.add_row("header + JSON", "", f"{rep.disk_bytes - rep.payload_bytes:,}", "", "")
        total = rep.disk_bytes
    t.add_row("total", f"{rep.total_mib:.3f}", f"{total:,}", f"{rep.numel:,}",
              str(sum(s.n_quantized for s in rep.groups.values())), style="bold")
    return t


def quantize(
    variant: Annotated[str, typer.Argument(help="Variant name (see 'mbq variants list') or a .toml/.json bit map.")],
    model: ModelRef = "default",
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", file_okay=False,
                     help="Artifact folder (default: <registry stem>-artifacts/variants/<short hash>-<name>/ "
                          "beside the --db registry, e.g. mbq-artifacts/ for mbq.db)."),
    ] = None,
    list_layers: Annotated[
        bool, typer.Option("--list-layers", help="Print every Linear layer with group, shape and bits; write nothing.")
    ] = False,
    calib_episodes: Annotated[
        Optional[int], typer.Option(
            "--calib-episodes", min=1, max=256, show_default=False,
            help="GPTQ/AWQ/SmoothQuant: planning problems the calibration data is drawn from (default 8). Another "
                 "recipe is another variant: new hash, its own artifact and registry entry, named "
                 "<variant>-calib<N>-seed<S>. For a variant with _static or _omse activations it sets their "
                 "recipe. Refused where nothing is calibrated (rtn/hqq weights with dynamic activations, w8a8).")
    ] = None,
    calib_seed: Annotated[
        Optional[int], typer.Option(
            "--calib-seed", min=0, show_default=False,
            help="GPTQ/AWQ/SmoothQuant (and static or OMSE activations): seed of the calibration problems and action "
                 "samples (default 0); as --calib-episodes.")
    ] = None,
    device: DeviceOption = "auto",
    db: DbOption = DEFAULT_DB,
) -> None:
    """Quantize the model under VARIANT and write the packed artifact (safetensors + JSON).

    GPTQ and AWQ run their calibration forward on --device (their statistics and the rounding itself
    stay on the CPU, in float64); the artifact is the same file on every device.

    The variant is recorded in the --db registry with its sizes and artifact folder, and the folder
    also gets `bitmap.toml`, a bit-map file of exactly this variant, so `mbq plan --variant
    <folder>/bitmap.toml` plans it (needed for a calibration recipe other than the default one).
    """
    from mbq.quant import resolve_variant, size_report, write_artifact
    from mbq.quant.calib import CALIBRATED_METHODS, with_recipe
    from mbq.quant.groups import all_linears, group_of
    from mbq.quant.variants import bitmap_file_text

    check_variant_name(variant)
    pick_device(device)
    recipe = calib_episodes is not None or calib_seed is not None
    if list_layers and recipe:
        raise ConfigError("--calib-episodes and --calib-seed choose how a variant is quantized; --list-layers "
                          "quantizes nothing")
    if not list_layers:  # before the model is loaded: the default folder's parents are known already
        check_writable_dir(out if out is not None else db.parent / f"{db.stem}-artifacts" / "variants")
        _check_registry_writable(db)
    choice = load_model_ref(model, db, allow_preset=list_layers)
    net, label = choice.model, choice.label
    rv = resolve_variant(variant, net)
    if recipe:
        rv = with_recipe(rv, calib_episodes, calib_seed)
    if list_layers:
        t = Table(title=f"{rv.name} [{rv.short_hash}] on {label}")
        for c in ("layer", "group", "shape (O x I)", "bits"):
            t.add_column(c)
        for name, mod in all_linears(net).items():
            b = rv.bitmap.get(name)
            shown = "fp32 (never quantized)" if b is None else _bits_label(b)
            t.add_row(name, group_of(name), f"{mod.out_features} x {mod.in_features}", shown)
        console.print(t)
        return
    folder = out or db.parent / f"{db.stem}-artifacts" / "variants" / f"{rv.short_hash}-{_safe(rv.name)}"
    meta = {"model": label, "model_weight_hash": getattr(net, "weight_hash", None) or
            (getattr(net, "info", None) or {}).get("weight_hash")}
    if rv.method in CALIBRATED_METHODS or rv.act_bits:  # only calibration runs the model
        from mbq.device import to_device

        net = to_device(net, device)
    with console.status(f"quantizing {rv.name} ..."):
        info = write_artifact(net, rv, folder, extra_meta=meta)
    (folder / "bitmap.toml").write_text(bitmap_file_text(rv), encoding="utf-8")
    rep = size_report(net, rv, disk_bytes=info.disk_bytes)
    _record(db, choice, rv, rep, info.disk_bytes, folder)
    console.print(_size_table(rep, f"{rv.name}  [{rv.short_hash}]  family {rv.family}, method {rv.method}"))
    if rv.method in CALIBRATED_METHODS:
        o = rv.options
        console.print(f"calibration recipe: {o['calib_episodes']} episodes, seed {o['calib_seed']} (part of the hash)")
    console.print(f"wrote {folder}  ({info.disk_bytes:,} bytes on disk: weights {info.weights_bytes:,}, "
                  f"sha256 {info.sha256[:16]}...); recorded in {db}; plan it with "
                  f"`mbq plan --variant {folder / 'bitmap.toml'}`" + ("" if rv.source != "named" or recipe else
                                                                     f" or `--variant {rv.name}`"))


def _check_registry_writable(db: Path) -> None:
    """The registry quantize records into must be writable (checked before any work)."""
    from mbq.db import open_registry

    open_registry(db).close()


def _record(db: Path, choice: ModelChoice, rv, rep, disk_bytes: int, folder: Path) -> None:
    """Record the model, the variant (by content hash) and its sizes and artifact folder in the registry."""
    from mbq.db import open_registry

    net, name, path = choice.model, choice.name, choice.path
    info = getattr(net, "info", None) or {}
    whash = info.get("weight_hash")
    if not whash:
        from mbq.model import weight_hash

        whash = weight_hash(net.state_dict())
    with open_registry(db) as reg:
        mid = reg.upsert_model(name, whash, path, info.get("config"))
        vid = reg.upsert_variant(rv.content_hash, rv.name, bitmap=dict(rv.bitmap), method=rv.method,
                                 options=dict(rv.options), family=rv.family, encoder_bits=rv.encoder_bits,
                                 predictor_bits=rv.predictor_bits, retention_pct=rv.retention_pct,
                                 retention_order=rv.retention_order, config=rv.to_dict())
        reg.set_variant_size(vid, mid, size_mib=rep.total_mib, groups={g: rep.mib(g) for g in rep.groups},
                             disk_bytes=disk_bytes, artifact_path=str(folder))


variants_app = typer.Typer(help="Named quantization variants and bit maps.", no_args_is_help=True)


@variants_app.command("list")
def variants_list(model: SizeModelRef = "default", as_json: JsonFlag = False, db: DbOption = DEFAULT_DB) -> None:
    """Every named variant with its content hash and sizes for the model."""
    from mbq.quant import list_variant_names, resolve_variant, size_report
    from mbq.quant.variants import list_act_variant_names

    net, label = _load(model, allow_preset=True, db=db)
    t = Table(title=f"variants on {label} (MiB: the study's size convention)", box=box.SIMPLE_HEAD, pad_edge=False)
    t.add_column("name", no_wrap=True)
    t.add_column("hash", no_wrap=True)
    t.add_column("family", no_wrap=True)
    t.add_column("enc", no_wrap=True)
    t.add_column("pred", no_wrap=True)
    t.add_column("enc act", no_wrap=True)
    t.add_column("pred act", no_wrap=True)
    t.add_column("MiB", justify="right", no_wrap=True)
    t.add_column("same as", overflow="fold")
    first: dict[str, str] = {}
    docs = []
    for n in list_variant_names() + list_act_variant_names():
        rv = resolve_variant(n, net)
        rep = size_report(net, rv)
        same = first.setdefault(rv.content_hash, n)
        docs.append({"name": n, "content_hash": rv.content_hash, "family": rv.family,
                     "encoder": _group_label(rv, "encoder"), "predictor": _group_label(rv, "predictor"),
                     "encoder_act": rv.act_label("encoder"), "predictor_act": rv.act_label("predictor"),
                     "encoder_act_bits": rv.encoder_act_bits, "predictor_act_bits": rv.predictor_act_bits,
                     "size_mib": rep.total_mib, "same_as": None if same == n else same})
        t.add_row(n, rv.content_hash[:8], rv.family, _group_label(rv, "encoder"), _group_label(rv, "predictor"),
                  rv.act_label("encoder"), rv.act_label("predictor"), f"{rep.total_mib:.3f}", "" if same == n else same)
    if as_json:
        emit_json({"model": label, "variants": docs})
        return
    console.print(t)
    console.print("Names also accepted: eEpP (E, P in 2..8, 16, 32), ret<pct>_tail|head, suffixes _asym and "
                  "_g32|_g64|_g128 (e.g. uniform_int4_asym_g128), or a .toml/.json bit-map file. Activation "
                  "widths (4..16): wWaA, eEaApPaB, suffixes _sq|_omse, _tensor|_static (docs/activations.md).")


@variants_app.command("show")
def variants_show(
    variant: Annotated[str, typer.Argument(help="Variant name or a .toml/.json bit map.")],
    model: SizeModelRef = "default",
    as_json: JsonFlag = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """What a variant means, its identity, bits per group and sizes."""
    from mbq.quant import aliases_of, describe_name, resolve_variant, size_report
    from mbq.quant.variants import FP16_NOTE

    check_variant_name(variant)
    net, label = _load(model, allow_preset=True, db=db)
    rv = resolve_variant(variant, net)
    try:
        desc = describe_name(rv.name) if rv.source == "named" else f"bit map from {rv.source}"
    except ConfigError:
        desc = ""
    ops = None
    if not any(p.is_meta for p in net.parameters()):  # MACs are counted on a forward: real weights only
        from mbq.quant.bitops import bitops, linear_macs

        ops = bitops(rv, linear_macs(net))
    if as_json:
        rep = size_report(net, rv)
        emit_json({
            "name": rv.name, "description": desc, "source": rv.source, "content_hash": rv.content_hash,
            "family": rv.family, "method": rv.method, "options": dict(rv.options), "rest_bits": rv.rest_bits,
            "same_as": list(aliases_of(rv, net)), "model": label,
            "layers": {g: dict(layers) for g, layers in rv.layers_by_group().items()},
            "act_bits": {g: {n: rv.input_bits().get(n) for n in layers} for g, layers in rv.layers_by_group().items()},
            "act_options": dict(rv.act_options) if rv.act_bits else None,
            "encoder_act_bits": rv.encoder_act_bits, "predictor_act_bits": rv.predictor_act_bits,
            "bitops": ops,
            "groups": {g: {"paper_mib": s.paper_mib, "payload_bytes": s.payload_bytes, "values": s.numel,
                           "int_layers": s.n_quantized} for g, s in rep.groups.items()},
            "total_mib": rep.total_mib, "payload_bytes": rep.payload_bytes,
        })
        return
    console.print(f"[bold]{rv.name}[/bold]: {desc}")
    if rv.source == "named" and rv.name == "fp32":
        console.print(FP16_NOTE)
    console.print(f"content hash {rv.content_hash}")
    console.print(f"family {rv.family}; method {rv.method} {dict(rv.options)}; other tensors stored at {rv.rest_bits} bits")
    al = aliases_of(rv, net)
    if al:
        console.print(f"same configuration as: {', '.join(al)}")
    for g, layers in rv.layers_by_group().items():
        counts: dict[int, int] = {}
        for b in layers.values():
            counts[b] = counts.get(b, 0) + 1
        console.print(f"  {g}: " + ", ".join(f"{c} layer(s) at {b} bits" for b, c in sorted(counts.items()))
                      + f"; activations {rv.act_label(g)}")
    if rv.act_bits:
        o = rv.act_options
        how = "static per tensor" if o["mode"] == "static" else f"dynamic per {o['granularity']}"
        recipe = (f", calibrated on {o['calib_episodes']} episodes, seed {o['calib_seed']} (part of the hash)"
                  if "calib_seed" in json.loads(rv.identity_json())["act_options"] else "")
        console.print(f"activation scales: {how}{recipe}")
    if ops is not None:
        console.print(f"BitOps (weight bits x activation bits x MACs of one encoded frame and one predictor step): "
                      f"{ops['total']:.4g} (encoder {ops['encoder']:.4g}, predictor {ops['predictor']:.4g})")
    console.print(_size_table(size_report(net, rv), f"sizes on {label}"))


def register(app: typer.Typer) -> None:
    """Add `mbq quantize` and the `mbq variants` sub-app."""
    app.command("quantize")(quantize)
    app.add_typer(variants_app, name="variants")
