"""Checkpoints: safetensors weights + a JSON sidecar. Loading never unpickles.

A checkpoint is a folder with

- ``model.safetensors``: the state dict (exactly DINO-WM's names and shapes for the configuration);
- ``model.json``: format and version, the configuration, the normalisation statistics, the weight hash
  (sha256 over names, dtypes, shapes and bytes, see `weight_hash`), the sha256 and size of the weight
  file, and provenance: seed, dataset hash, code version, training metrics.

The weight file is checked against the sidecar before it is parsed, so a tampered or truncated file
raises mbq.errors.IntegrityError, as does any structural mismatch.
"""

from __future__ import annotations

import hashlib
import json
import os
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from mbq import __version__
from mbq.errors import ConfigError, IntegrityError, UnknownNameError
from mbq.model.config import ModelConfig, get_preset
from mbq.model.world import Normalization, WorldModelNet

FORMAT = "mbq-world-model"
FORMAT_VERSION = 1
WEIGHTS_NAME = "model.safetensors"
META_NAME = "model.json"


# Models shipped with mbq, by the name that loads them: the Wall default and the PushT model.
SHIPPED_MODELS: dict[str, str] = {"default": "default", "pusht": "pusht"}  # name -> folder under mbq/assets


def default_model_path() -> Path:
    """The folder of the shipped default model (mbq/assets/default)."""
    return shipped_model_path("default")


def shipped_model_path(name: str) -> Path:
    """The folder of a shipped model by name ('default': the Wall default; 'pusht': the PushT model)."""
    if name not in SHIPPED_MODELS:
        raise UnknownNameError("shipped model", name, sorted(SHIPPED_MODELS))
    return Path(str(resources.files("mbq") / "assets" / SHIPPED_MODELS[name]))


def weight_hash(state_dict: dict[str, torch.Tensor]) -> str:
    """sha256 (hex) over every tensor's name, dtype, shape and bytes, in name order.

    Independent of file layout, so it identifies the weights whether they sit in memory or on disk.
    """
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().to("cpu").contiguous()
        h.update(f"{name}|{str(t.dtype).removeprefix('torch.')}|{list(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def build_model(
    preset: str | ModelConfig = "wall-small",
    *,
    device: str | torch.device = "cpu",
    seed: int = 0,
    norm: Normalization | None = None,
) -> WorldModelNet:
    """A freshly initialised world model of a preset name or a ModelConfig.

    device="meta" builds the structure without allocating memory (for counting and sizing).
    Initialisation is deterministic for a seed and leaves the global RNG untouched.
    """
    cfg = get_preset(preset) if isinstance(preset, str) else preset
    if str(device) == "meta":
        with torch.device("meta"):
            return WorldModelNet(cfg, norm)
    # built on the CPU whatever torch's default device is (the CPU's initialisation is the reproducible one)
    with torch.random.fork_rng(devices=[]), torch.device("cpu"):
        torch.manual_seed(seed)
        model = WorldModelNet(cfg, norm)
    return model.to(device)


def save_checkpoint(
    model: WorldModelNet,
    out_dir: str | os.PathLike,
    *,
    seed: int | None = None,
    dataset_hash: str | None = None,
    metrics: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write model.safetensors and model.json into out_dir (created); returns the folder.

    The sidecar records the configuration, normalisation, hashes and the provenance given here.
    Files are written to temporary names and renamed, so a crash never leaves a half checkpoint.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    blob = st_save(sd, metadata={"format": FORMAT})
    meta: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": model.config.to_dict(),
        "normalization": model.normalization.to_dict(),
        "weight_hash": weight_hash(sd),
        "file_sha256": hashlib.sha256(blob).hexdigest(),
        "file_bytes": len(blob),
        "seed": seed,
        "dataset_hash": dataset_hash,
        "code_version": __version__,
        "metrics": metrics or {},
    }
    if extra:
        meta.update(extra)
    _atomic_write(out / WEIGHTS_NAME, blob)
    _atomic_write(out / META_NAME, (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode())
    model.info = meta
    return out


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _resolve(path: Path) -> Path:
    """The folder of a checkpoint given the folder, its model.json or its model.safetensors."""
    return path.parent if path.is_file() else path


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON sidecar of a checkpoint (folder, model.json or model.safetensors path)."""
    folder = _resolve(Path(path))
    meta_path = folder / META_NAME
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise IntegrityError(f"{meta_path} is missing; a checkpoint needs {META_NAME} beside {WEIGHTS_NAME}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise IntegrityError(f"{meta_path} is not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise IntegrityError(f"{meta_path} is not an mbq world-model checkpoint")
    if not isinstance(meta.get("format_version"), int) or meta["format_version"] > FORMAT_VERSION:
        raise IntegrityError(f"{meta_path} has format version {meta.get('format_version')!r}; upgrade mbq to read it")
    return meta


def load_checkpoint(path: str | os.PathLike, *, device: str | torch.device = "cpu") -> WorldModelNet:
    """Load a checkpoint folder (or its model.json / model.safetensors) into an eval-mode model.

    Raises IntegrityError when the weight file does not match its recorded sha256 (tampered or
    truncated), cannot be parsed, or does not match the configuration's names and shapes.
    """
    folder = _resolve(Path(path))
    meta = read_metadata(folder)
    wpath = folder / WEIGHTS_NAME
    try:
        blob = wpath.read_bytes()
    except FileNotFoundError:
        raise IntegrityError(f"{wpath} is missing") from None
    if hashlib.sha256(blob).hexdigest() != meta.get("file_sha256"):
        raise IntegrityError(
            f"{wpath} does not match the sha256 recorded in {META_NAME} (tampered or truncated); "
            "restore the file or retrain the model"
        )
    try:
        sd = st_load(blob)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise IntegrityError(f"{wpath} is not a readable safetensors file ({e})") from None
    try:
        cfg = ModelConfig.from_dict(meta["config"])
        norm = Normalization.from_dict(meta["normalization"])
    except (KeyError, ConfigError) as e:
        raise IntegrityError(f"{folder / META_NAME} has a malformed configuration ({e})") from None
    with torch.device("cpu"):  # the weights are read onto the CPU, whatever torch's default device is
        model = WorldModelNet(cfg, norm)
    expected = model.state_dict()
    missing, unexpected = sorted(set(expected) - set(sd)), sorted(set(sd) - set(expected))
    bad = [k for k in expected if k in sd and (sd[k].shape != expected[k].shape)]
    if missing or unexpected or bad:
        raise IntegrityError(
            f"{wpath} does not fit its configuration: missing {missing[:5]}, unexpected {unexpected[:5]}, "
            f"wrong shape {bad[:5]}"
        )
    model.load_state_dict(sd, strict=True, assign=True)
    model.info = meta
    return model.to(device).eval()


def load_model(ref: str | os.PathLike = "default", *, device: str | torch.device = "cpu") -> WorldModelNet:
    """Resolve a model reference: a shipped model's name ('default': the Wall default, 'pusht': the
    PushT model; see SHIPPED_MODELS) or a checkpoint path.

    The registry resolves its own model names to paths before calling this.
    """
    if str(ref) in SHIPPED_MODELS:
        return load_checkpoint(shipped_model_path(str(ref)), device=device)
    path = Path(ref)
    if not path.exists():
        raise UnknownNameError(
            "model", str(ref), sorted(SHIPPED_MODELS), hint="or a checkpoint folder / model.json written by 'mbq train'"
        )
    return load_checkpoint(path, device=device)
