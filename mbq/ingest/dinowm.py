"""Import a real DINO-WM run (gaoyuezhou/dino_wm) as an mbq world model, without unpickling code.

A DINO-WM run folder holds ``hydra.yaml`` (the resolved training configuration) and
``checkpoints/model_latest.pth``, a ``torch.save`` of a dict of WHOLE modules: ``predictor``
(models.vit.ViTPredictor), ``decoder`` (models.vqvae.VQVAE), ``proprio_encoder`` and ``action_encoder``
(models.proprio.ProprioceptiveEmbedding), optimiser objects (accelerate), and ``epoch``. The frozen
encoder is not saved: its DINOv2 weights come from a separate file (``dinov2_vits14_pretrain.pth``, a
plain state dict, or a ``.safetensors``).

The steps, each a public function so that tests and other tools can use them alone:

1. `read_hydra(path)` reads hydra.yaml with PyYAML's safe loader, strict about duplicate keys,
   anchors and tags (`parse_yaml`), into `HydraSettings`.
2. `read_checkpoint(path)` reads model_latest.pth with `mbq.ingest.safe_pickle` (allow-list of DINO-WM's
   classes mapped to state-collecting shims; the optimisers are dropped).
3. `read_dinov2(path)` reads the encoder weights (safe unpickler or safetensors).
4. `config_from_hydra(settings, ...)` builds the matching `mbq.model.ModelConfig`.
5. `map_weights(model, ckpt, dinov2)` maps every tensor onto mbq's names (DINO-WM's own names are kept
   by mbq.model, so the mapping is a prefix per group) and checks every shape, naming the tensor.
6. `stats_from_file` / `stats_from_dataset` give the normalisation statistics the checkpoint lacks.
7. `import_dinowm(...)` does all of it and writes an mbq checkpoint (safetensors + JSON) with provenance.

DINOv2's position embedding (1 x 1370 x 384 for ViT-S/14, a 37 x 37 grid from 518 px) is stored as is:
mbq's encoder resizes it to the run-time grid itself (mbq.model.vit.DinoViT.pos_embedding), as DINOv2 does.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import torch

from mbq import __version__
from mbq.errors import ConfigError, InputError, IntegrityError, MbqError, UnsafePickleError
from mbq.ingest import safe_pickle
from mbq.ingest.safe_pickle import Dropped, ModuleShim

__all__ = [
    "HydraSettings",
    "DinoWMCheckpoint",
    "ImportResult",
    "parse_yaml",
    "read_hydra",
    "hydra_settings",
    "read_checkpoint",
    "read_dinov2",
    "config_from_hydra",
    "map_weights",
    "stats_from_file",
    "stats_from_dataset",
    "import_dinowm",
    "sha256_file",
    "CHECKPOINT_RELPATH",
]

CHECKPOINT_RELPATH = Path("checkpoints") / "model_latest.pth"

# DINO-WM's VWorldModel sizes the encoder input so that the decoder (x16) returns img_size:
# side patches = img_size // 16, encoder image = side patches * DINOv2 patch size (224 -> 14 x 14 at 196 px).
DECODER_SCALE = 16

# DINOv2 backbones by torch.hub name: (dim, depth, heads); stored position grid 37 x 37 (518 px / 14).
DINOV2_SHAPES: dict[str, tuple[int, int, int]] = {
    "dinov2_vits14": (384, 12, 6),
    "dinov2_vitb14": (768, 12, 12),
    "dinov2_vitl14": (1024, 24, 16),
}
DINOV2_POS_GRID = 37
DINOV2_PATCH = 14


# ==================================================================================================
# 1. hydra.yaml through PyYAML's safe loader, strict


def _strict_loader():
    """A yaml.SafeLoader that also refuses what a resolved Hydra file never holds and a silent reading
    would get wrong: duplicate keys (PyYAML keeps the last), anchors and aliases, explicit tags."""
    import yaml  # noqa: PLC0415

    class Strict(yaml.SafeLoader):
        def compose_node(self, parent, index):  # noqa: ANN001
            event = self.peek_event()
            if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
                raise yaml.MarkedYAMLError(problem="anchors and aliases are not read", problem_mark=event.start_mark)
            if getattr(event, "tag", None) is not None and not isinstance(event, yaml.ScalarEvent) or (
                    isinstance(event, yaml.ScalarEvent) and event.tag is not None and event.implicit == (False, False)):
                raise yaml.MarkedYAMLError(problem=f"explicit tag {event.tag} is not read", problem_mark=event.start_mark)
            return super().compose_node(parent, index)

        def construct_mapping(self, node, deep=False):  # noqa: ANN001
            seen = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                try:
                    fresh = key not in seen
                except TypeError:
                    raise yaml.MarkedYAMLError(problem="a mapping key must be a plain value",
                                               problem_mark=key_node.start_mark) from None
                if not fresh:
                    raise yaml.MarkedYAMLError(problem=f"duplicate key {key!r}", problem_mark=key_node.start_mark)
                seen.add(key)
            return super().construct_mapping(node, deep=deep)

    return Strict


def parse_yaml(text: str, source: str = "<yaml>") -> Any:
    """hydra.yaml text -> nested dicts/lists of str, int, float, bool and None (PyYAML's safe loader).

    One document only; duplicate keys, anchors, aliases and explicit tags are refused. Every error is
    a ConfigError naming the line.
    """
    import yaml  # noqa: PLC0415

    loader = None
    try:
        loader = _strict_loader()(text)  # the reader already checks the characters
        return loader.get_single_data()
    except yaml.MarkedYAMLError as e:
        marks = [m for m in (e.context_mark, e.problem_mark) if m is not None]
        where = f"line {min(m.line for m in marks) + 1}: " if marks else ""  # where the bad construct starts
        what = "; ".join(x for x in (e.context, e.problem) if x) or "malformed YAML"
        raise ConfigError(f"{source}: {where}{what}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{source}: malformed YAML ({e})") from None
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply") from None
    finally:
        if loader is not None:
            loader.dispose()


# ==================================================================================================
# 2. hydra.yaml -> settings


@dataclass(frozen=True)
class HydraSettings:
    """The training settings of a DINO-WM run that decide the model's shape and inputs.

    img_size is DINO-WM's image size (224 for Wall); the encoder sees (img_size // 16) * 14 pixels.
    """

    img_size: int
    frameskip: int
    num_hist: int
    action_emb_dim: int
    proprio_emb_dim: int
    concat_dim: int = 1
    num_action_repeat: int = 1
    num_proprio_repeat: int = 1
    normalize_action: bool = True
    encoder_name: str = "dinov2_vits14"
    predictor_depth: int = 6
    predictor_heads: int = 16
    predictor_dim_head: int = 64
    predictor_mlp_dim: int = 2048
    predictor_dropout: float = 0.0
    predictor_emb_dropout: float = 0.0
    decoder: dict[str, Any] | None = None  # channel, n_res_block, n_res_channel, n_embed, quantize
    env_name: str | None = None
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def encoder_img_size(self) -> int:
        """The side of the images DINO-WM's encoder sees (196 for img_size 224)."""
        return (self.img_size // DECODER_SCALE) * DINOV2_PATCH

    def summary(self) -> dict[str, Any]:
        """The settings as a JSON-ready dict (for provenance)."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "raw"}
        return d


_INTERP = re.compile(r"\$\{([A-Za-z_][\w]*(?:\.[A-Za-z_][\w]*)*)\}$")


def _lookup(cfg: dict, path: str, depth: int = 0) -> Any:
    """The value at a dotted path; a plain `${other.key}` interpolation (left unresolved in a Hydra
    `.hydra/config.yaml`) is followed to the key it names."""
    node: Any = cfg
    for part in path.split("."):
        node = node.get(part) if isinstance(node, dict) else None
        if node is None:
            return None
    if isinstance(node, str) and depth < 8:
        m = _INTERP.match(node)
        if m:
            return _lookup(cfg, m.group(1), depth + 1)
    return node


def _get(cfg: dict, path: str, source: str, kind: type, default: Any = ...) -> Any:
    """The setting at a dotted path, checked to be of `kind` (int, float, bool or str)."""
    node = _lookup(cfg, path)
    if node is None:
        if default is ...:
            raise ConfigError(f"{source}: missing setting '{path}' (DINO-WM writes it into hydra.yaml)")
        return default
    is_num = isinstance(node, (int, float)) and not isinstance(node, bool)
    if kind is float and is_num:
        return float(node)
    if (kind is int and isinstance(node, int) and not isinstance(node, bool)) or (kind in (bool, str) and isinstance(node, kind)):
        return node
    raise ConfigError(f"{source}: setting '{path}' is {node!r}, expected {kind.__name__}")


def hydra_settings(cfg: dict[str, Any], source: str = "hydra.yaml") -> HydraSettings:
    """Pick the model-relevant settings out of a parsed hydra.yaml; ConfigError names what is missing."""
    if not isinstance(cfg, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level")
    enc = cfg.get("encoder") if isinstance(cfg.get("encoder"), dict) else {}
    enc_target = str(enc.get("_target_", ""))
    if enc_target and "dino" not in enc_target.lower():
        raise ConfigError(f"{source}: encoder {enc_target!r} is not DINOv2; mbq imports DINO-WM runs with a DINOv2 encoder")
    dec = cfg.get("decoder")
    has_decoder = _get(cfg, "has_decoder", source, bool, True)
    decoder = None
    if has_decoder and isinstance(dec, dict):
        decoder = {
            "channel": _get(cfg, "decoder.channel", source, int, 128),
            "n_res_block": _get(cfg, "decoder.n_res_block", source, int, 2),
            "n_res_channel": _get(cfg, "decoder.n_res_channel", source, int, 32),
            "n_embed": _get(cfg, "decoder.n_embed", source, int, 512),
            "quantize": _get(cfg, "decoder.quantize", source, bool, True),
        }
    env = cfg.get("env")
    s = HydraSettings(
        img_size=_get(cfg, "img_size", source, int),
        frameskip=_get(cfg, "frameskip", source, int),
        num_hist=_get(cfg, "num_hist", source, int),
        action_emb_dim=_get(cfg, "action_emb_dim", source, int),
        proprio_emb_dim=_get(cfg, "proprio_emb_dim", source, int),
        concat_dim=_get(cfg, "concat_dim", source, int, 1),
        num_action_repeat=_get(cfg, "num_action_repeat", source, int, 1),
        num_proprio_repeat=_get(cfg, "num_proprio_repeat", source, int, 1),
        normalize_action=_get(cfg, "normalize_action", source, bool, True),
        encoder_name=str(enc.get("name", "dinov2_vits14")),
        predictor_depth=_get(cfg, "predictor.depth", source, int),
        predictor_heads=_get(cfg, "predictor.heads", source, int),
        predictor_dim_head=_get(cfg, "predictor.dim_head", source, int, 64),
        predictor_mlp_dim=_get(cfg, "predictor.mlp_dim", source, int),
        predictor_dropout=_get(cfg, "predictor.dropout", source, float, 0.0),
        predictor_emb_dropout=_get(cfg, "predictor.emb_dropout", source, float, 0.0),
        decoder=decoder,
        env_name=str(env.get("name")) if isinstance(env, dict) and env.get("name") is not None else None,
        raw=cfg,
    )
    for name in ("img_size", "frameskip", "num_hist", "action_emb_dim", "proprio_emb_dim", "predictor_depth",
                 "predictor_heads", "predictor_dim_head", "predictor_mlp_dim"):
        if getattr(s, name) < 1:
            raise ConfigError(f"{source}: {name} must be >= 1, got {getattr(s, name)}")
    if s.img_size < DECODER_SCALE:
        raise ConfigError(f"{source}: img_size {s.img_size} is smaller than DINO-WM's decoder scale {DECODER_SCALE}")
    if s.concat_dim != 1:
        raise ConfigError(
            f"{source}: concat_dim is {s.concat_dim}; mbq's world model tiles proprio and action embeddings onto "
            "every patch (DINO-WM's concat_dim: 1) and cannot import runs that add them as extra tokens"
        )
    if s.num_action_repeat != 1 or s.num_proprio_repeat != 1:
        raise ConfigError(
            f"{source}: num_action_repeat/num_proprio_repeat are {s.num_action_repeat}/{s.num_proprio_repeat}; "
            "mbq supports only 1 (the Wall setting)"
        )
    if "num_pred" in cfg and cfg["num_pred"] not in (1, None):
        raise ConfigError(f"{source}: num_pred is {cfg['num_pred']}; DINO-WM and mbq support only 1")
    return s


def read_hydra(path: str | os.PathLike) -> HydraSettings:
    """Read a DINO-WM run's hydra.yaml (the resolved training configuration) into HydraSettings."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{p} not found; a DINO-WM run folder holds hydra.yaml and checkpoints/model_latest.pth") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read {p}: {e}") from None
    return hydra_settings(parse_yaml(text, str(p)), str(p))


# ==================================================================================================
# 3. The checkpoint and the DINOv2 weights

_GROUPS = {  # checkpoint key -> (mbq submodule, the DINO-WM class it must be)
    "predictor": ("predictor", "models.vit.ViTPredictor"),
    "proprio_encoder": ("proprio_encoder", "models.proprio.ProprioceptiveEmbedding"),
    "action_encoder": ("action_encoder", "models.proprio.ProprioceptiveEmbedding"),
    "decoder": ("decoder", "models.vqvae.VQVAE"),
}


@dataclass
class DinoWMCheckpoint:
    """What model_latest.pth holds, as shims: modules by checkpoint key, the epoch, what was dropped."""

    modules: dict[str, ModuleShim]
    epoch: int | None
    dropped: list[str]
    other_keys: list[str]

    def state_dict(self, key: str) -> dict[str, torch.Tensor]:
        return self.modules[key].state_dict()


def read_checkpoint(path: str | os.PathLike, *, extra_dropped: tuple[str, ...] = ()) -> DinoWMCheckpoint:
    """Read a DINO-WM model_latest.pth with the restricted unpickler (never torch.load).

    extra_dropped: more class paths ("pkg.mod.Class") to admit as inert dropped objects, for optimiser
    wrappers of accelerate versions mbq does not list yet. Raises UnsafePickleError for any other
    unknown global, IntegrityError for a damaged file, InputError if required modules are missing.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p} not found; DINO-WM saves it as <run>/checkpoints/model_latest.pth")
    policy = safe_pickle.DINOWM_POLICY
    if extra_dropped:
        policy = policy.extend(policy.name, dropped=extra_dropped)
    try:
        obj = safe_pickle.load(p, policy)
    except UnsafePickleError as e:
        raise UnsafePickleError(f"{e}{_refusal_hint(p, policy)}") from None
    if not isinstance(obj, dict):
        raise InputError(f"{p} holds a {type(obj).__name__}, not DINO-WM's dict of modules")
    modules: dict[str, ModuleShim] = {}
    dropped: list[str] = []
    other: list[str] = []
    for k, v in obj.items():
        if isinstance(v, ModuleShim):
            modules[str(k)] = v
        elif isinstance(v, Dropped):
            dropped.append(f"{k} ({v.source})")
        elif k != "epoch":
            other.append(str(k))
    for key in ("predictor", "proprio_encoder", "action_encoder"):
        if key not in modules:
            raise InputError(
                f"{p} has no '{key}' module (found: {', '.join(sorted(map(str, obj))) or 'nothing'}); "
                "mbq needs the predictor and the proprio/action encoders of a DINO-WM run"
            )
    for key, m in modules.items():
        want = _GROUPS.get(key, (None, None))[1]
        if want is not None and m.source != want:
            raise InputError(f"{p}: '{key}' is a {m.source}, expected DINO-WM's {want}")
    epoch = obj.get("epoch")
    if isinstance(epoch, torch.Tensor) and epoch.numel() == 1:
        epoch = int(epoch.item())
    return DinoWMCheckpoint(modules, epoch if isinstance(epoch, int) else None, dropped, other)


def _refusal_hint(path: Path, policy: safe_pickle.Policy) -> str:
    """Every global of the file outside the policy (read from the opcodes, nothing is run), and a hint."""
    try:
        names = safe_pickle.pickle_globals(path)
    except MbqError:
        return ""
    refused = [n for n in names if tuple(n.rsplit(".", 1)) not in policy.table
               and tuple(n.replace("__builtin__.", "builtins.", 1).rsplit(".", 1)) not in policy.table]
    if not refused:
        return ""
    hint = f". All globals outside the allow-list: {', '.join(refused[:12])}{' ...' if len(refused) > 12 else ''}"
    if any(n.startswith(("models.dino", "dinov2.", "torch.hub")) for n in refused):
        hint += ". A run trained with train_encoder: true also pickles the encoder, which mbq does not read"
    if any(n.startswith(("accelerate.", "torch.optim.", "torch.amp.", "torch.cuda.amp.")) for n in refused):
        hint += ". Optimiser or accelerate classes can be admitted as inert dropped objects (--drop-class)"
    return hint


_DINOV2_WRAPPERS = ("model", "state_dict", "teacher", "student")
_DINOV2_PREFIXES = ("module.", "backbone.", "base_model.", "encoder.")


def read_dinov2(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read DINOv2 weights: a plain state dict `.pth` (restricted unpickler) or a `.safetensors` file.

    Common wrappers ({"model": sd}, "backbone." prefixes) are unwrapped. Returns name -> tensor.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"DINOv2 weight file {p} not found (DINO-WM uses dinov2_vits14_pretrain.pth)")
    if p.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            sd: Any = load_file(str(p))
        except (SafetensorError, OSError, ValueError) as e:
            raise IntegrityError(f"{p} is not a readable safetensors file ({e})") from None
    else:
        try:
            sd = safe_pickle.load_tensors(p)
        except UnsafePickleError as e:
            raise UnsafePickleError(
                f"{e}. The DINOv2 file must be a plain state dict (torch.save(model.state_dict())) or a .safetensors "
                "file; a whole pickled model is not read"
            ) from None
    for _ in range(2):
        if isinstance(sd, dict) and len(sd) <= 3:
            inner = [sd[k] for k in _DINOV2_WRAPPERS if isinstance(sd.get(k), dict)]
            if inner:
                sd = inner[0]
    if not isinstance(sd, dict) or not sd:
        raise InputError(f"{p} does not hold a state dict of DINOv2 weights")
    for prefix in _DINOV2_PREFIXES:
        if all(str(k).startswith(prefix) for k in sd):
            sd = {str(k)[len(prefix) :]: v for k, v in sd.items()}
    bad = [str(k) for k, v in sd.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise InputError(f"{p}: entries {bad[:5]} are not tensors; expected a DINOv2 state dict")
    if "pos_embed" not in sd or "patch_embed.proj.weight" not in sd:
        raise InputError(f"{p} lacks pos_embed / patch_embed.proj.weight; it is not a DINOv2 ViT state dict")
    if "register_tokens" in sd:
        raise InputError(f"{p} is a DINOv2 with register tokens; DINO-WM and mbq use the plain DINOv2 ViT")
    return {str(k): v for k, v in sd.items()}


def _dinov2_shape(dinov2: dict[str, torch.Tensor]) -> dict[str, int]:
    """dim, depth, patch, pos_grid, mlp_dim of a DINOv2 state dict."""
    pw = dinov2["patch_embed.proj.weight"]
    pos = dinov2["pos_embed"]
    if pw.ndim != 4 or pw.shape[1] != 3 or pw.shape[2] != pw.shape[3]:
        raise InputError(f"DINOv2 patch_embed.proj.weight has shape {tuple(pw.shape)}, expected (dim, 3, p, p)")
    n = pos.shape[1] - 1 if pos.ndim == 3 else -1
    grid = int(round(math.sqrt(n))) if n > 0 else 0
    if pos.ndim != 3 or grid * grid != n:
        raise InputError(f"DINOv2 pos_embed has shape {tuple(pos.shape)}, expected (1, 1 + g*g, dim)")
    depth = 0
    while f"blocks.{depth}.attn.qkv.weight" in dinov2:
        depth += 1
    if depth == 0:
        raise InputError("the DINOv2 weights have no blocks.0.attn.qkv.weight; chunked (blocks.0.0.*) weights are not supported")
    fc1 = dinov2.get("blocks.0.mlp.fc1.weight")
    if fc1 is None:
        raise InputError("the DINOv2 weights have no blocks.0.mlp.fc1.weight (SwiGLU backbones are not supported)")
    return {"dim": int(pw.shape[0]), "depth": depth, "patch": int(pw.shape[2]), "pos_grid": grid, "mlp_dim": int(fc1.shape[0])}


# ==================================================================================================
# 4. Settings -> mbq ModelConfig


# DINO-WM's env.name (conf/env/*.yaml) -> the mbq world (a registered mbq.env Task) of that name
DINOWM_WORLDS = {"wall": "wall", "pusht": "pusht"}


def world_of(settings: "HydraSettings", where: str = "hydra.yaml") -> str:
    """The mbq world of a DINO-WM run, from its hydra.yaml `env.name`; InputError naming any other."""
    name = settings.env_name
    if name is None:
        raise InputError(f"{where} has no env.name, so the run's world is unknown; mbq imports "
                         f"{' and '.join(DINOWM_WORLDS)} runs")
    if name not in DINOWM_WORLDS:
        raise InputError(f"{where}: the run's world is {name!r}, which mbq does not have; it imports "
                         f"{' and '.join(DINOWM_WORLDS)} runs (env.name {' or '.join(DINOWM_WORLDS)})")
    return DINOWM_WORLDS[name]


def config_from_hydra(
    settings: HydraSettings,
    *,
    dinov2: dict[str, torch.Tensor] | None = None,
    proprio_dim: int = 2,
    action_in: int | None = None,
    name: str = "dinowm-import",
) -> "Any":
    """The mbq ModelConfig of a DINO-WM run.

    dinov2: the encoder's state dict; without it the shape comes from the encoder name in hydra.yaml
    (dinov2_vits14 -> 384 wide, 12 blocks, 6 heads, a stored 37 x 37 position grid).
    proprio_dim: raw proprio numbers (2 for Wall); action_in: the action encoder's input width
    (frameskip x raw action dim; default frameskip x 2).
    """
    from mbq.model import DecoderConfig, EncoderConfig, ModelConfig, PredictorConfig

    if dinov2 is not None:
        sh = _dinov2_shape(dinov2)
        dim, depth, patch, grid = sh["dim"], sh["depth"], sh["patch"], sh["pos_grid"]
        if dim % 64:
            raise InputError(f"DINOv2 width {dim} is not a multiple of 64 heads' width")
        heads, mlp_ratio = dim // 64, sh["mlp_dim"] / dim
    else:
        if settings.encoder_name not in DINOV2_SHAPES:
            raise ConfigError(
                f"encoder {settings.encoder_name!r} is not a known DINOv2 backbone "
                f"({', '.join(DINOV2_SHAPES)}); give its weight file to read the shape from it"
            )
        dim, depth, heads = DINOV2_SHAPES[settings.encoder_name]
        patch, grid, mlp_ratio = DINOV2_PATCH, DINOV2_POS_GRID, 4.0
    side = settings.img_size // DECODER_SCALE
    action_in = settings.frameskip * 2 if action_in is None else action_in
    if action_in % settings.frameskip:
        raise InputError(
            f"the action encoder takes {action_in} numbers, which is not a multiple of frameskip {settings.frameskip}"
        )
    decoder = None
    if settings.decoder is not None:
        d = settings.decoder
        decoder = DecoderConfig(
            kind="vqvae", channels=d["channel"], res_blocks=d["n_res_block"], res_channels=d["n_res_channel"],
            n_embed=d["n_embed"],
        )
    return ModelConfig(
        name=name,
        encoder=EncoderConfig(
            img_size=side * patch, patch_size=patch, dim=dim, depth=depth, heads=heads, mlp_ratio=mlp_ratio,
            pos_grid=None if grid == side else grid, layerscale_init=1e-5, ln_eps=1e-6,
        ),
        predictor=PredictorConfig(
            depth=settings.predictor_depth, heads=settings.predictor_heads, dim_head=settings.predictor_dim_head,
            mlp_dim=settings.predictor_mlp_dim, dropout=settings.predictor_dropout,
            emb_dropout=settings.predictor_emb_dropout,
        ),
        decoder=decoder,
        proprio_dim=proprio_dim,
        proprio_emb_dim=settings.proprio_emb_dim,
        action_dim=action_in // settings.frameskip,
        action_emb_dim=settings.action_emb_dim,
        frameskip=settings.frameskip,
        num_hist=settings.num_hist,
        task=DINOWM_WORLDS.get(settings.env_name or "wall", "wall"),
    )


# ==================================================================================================
# 5. Weights: mapping and shape checks


def _infer_dim_head(settings: HydraSettings, ckpt: DinoWMCheckpoint) -> HydraSettings:
    """DINO-WM's predictor config leaves dim_head at its default (64) and hydra.yaml then omits it; a run
    that set it otherwise is recognised from the first to_qkv weight (3 * heads * dim_head rows)."""
    pred_cfg = settings.raw.get("predictor")
    if isinstance(pred_cfg, dict) and "dim_head" in pred_cfg:
        return settings
    qkv = ckpt.state_dict("predictor").get("transformer.layers.0.0.to_qkv.weight")
    if qkv is None or qkv.ndim != 2 or qkv.shape[0] % (3 * settings.predictor_heads):
        return settings  # the shape check reports the problem with the tensor's name
    return replace(settings, predictor_dim_head=qkv.shape[0] // (3 * settings.predictor_heads))


def _check_module_attrs(ckpt: DinoWMCheckpoint, settings: HydraSettings, source: str) -> None:
    """Cross-check what the pickled modules say about themselves against hydra.yaml and mbq's maths."""
    pred = ckpt.modules["predictor"]
    for name, m in pred.named_modules():
        where = f"predictor.{name}" if name else "predictor"
        a = m.attrs
        if m.source == "models.vit.Attention":
            if "heads" in a and a["heads"] != settings.predictor_heads:
                raise InputError(
                    f"{source}: {where} has {a['heads']} heads but hydra.yaml says predictor.heads = "
                    f"{settings.predictor_heads}"
                )
            if isinstance(a.get("scale"), float) and abs(a["scale"] - settings.predictor_dim_head**-0.5) > 1e-6:
                raise InputError(
                    f"{source}: {where} scales attention by {a['scale']}, which is not 1/sqrt(dim_head = "
                    f"{settings.predictor_dim_head})"
                )
            if "to_out" in m.modules and m.modules["to_out"] is not None and m.modules["to_out"].source.endswith("Identity"):
                raise InputError(f"{source}: {where}.to_out is an Identity (heads * dim_head == dim); mbq needs the projection")
        if m.source == "torch.nn.modules.normalization.LayerNorm" and abs(float(a.get("eps", 1e-5)) - 1e-5) > 1e-12:
            raise InputError(f"{source}: {where} uses LayerNorm eps {a.get('eps')}; mbq's predictor uses 1e-5")
        if m.source == "torch.nn.modules.activation.GELU" and a.get("approximate", "none") != "none":
            raise InputError(f"{source}: {where} uses GELU approximate={a.get('approximate')!r}; mbq uses the exact GELU")
    for key in ("proprio_encoder", "action_encoder"):
        conv = ckpt.modules[key].modules.get("patch_embed")
        if conv is not None:
            for attr, want in (("kernel_size", (1,)), ("stride", (1,))):
                if attr in conv.attrs and tuple(conv.attrs[attr]) != want:
                    raise InputError(f"{source}: {key}.patch_embed has {attr} {conv.attrs[attr]}; mbq supports only 1")


def _shape_error(name: str, got: tuple, want: tuple, origin: str) -> InputError:
    return InputError(
        f"tensor {name} from {origin} has shape {list(got)}, but the model built from hydra.yaml expects "
        f"{list(want)}; the checkpoint and hydra.yaml do not belong together, or the run is not DINO-WM's layout"
    )


def map_weights(
    expected: dict[str, torch.Tensor],
    ckpt: DinoWMCheckpoint,
    dinov2: dict[str, torch.Tensor],
    *,
    ckpt_name: str = "model_latest.pth",
    dinov2_name: str = "the DINOv2 file",
) -> dict[str, torch.Tensor]:
    """Map the checkpoint's and DINOv2's tensors onto the mbq state dict `expected` (name -> tensor,
    e.g. from a meta-device model), checking that every name is present and every shape matches.

    Returns name -> tensor (float32, CPU) covering exactly `expected`'s names.
    Raises InputError naming the first missing, unexpected or wrongly shaped tensor.
    """
    sources: dict[str, tuple[dict[str, torch.Tensor], str]] = {"encoder": (dinov2, dinov2_name)}
    for key, (group, _cls) in _GROUPS.items():
        if key in ckpt.modules:
            sources[group] = (ckpt.state_dict(key), f"{ckpt_name} ['{key}']")
    groups_expected = {name.split(".", 1)[0] for name in expected}
    for group in sorted(groups_expected):
        if group not in sources:
            raise InputError(f"the model needs '{group}' weights, but {ckpt_name} has no '{group}' module")
    out: dict[str, torch.Tensor] = {}
    used: dict[str, set[str]] = {g: set() for g in sources}
    for name, want in expected.items():
        group, sub = name.split(".", 1)
        sd, origin = sources[group]
        if sub not in sd:
            raise InputError(f"tensor {sub} is missing from {origin} (mbq name {name})")
        t = sd[sub]
        if tuple(t.shape) != tuple(want.shape):
            raise _shape_error(f"{sub} ({name})", tuple(t.shape), tuple(want.shape), origin)
        if not (t.is_floating_point() or t.dtype == want.dtype):
            raise InputError(f"tensor {sub} from {origin} has dtype {t.dtype}, expected a float tensor")
        out[name] = t.detach().to(dtype=want.dtype if want.is_floating_point() else t.dtype)
        used[group].add(sub)
    for group, (sd, origin) in sources.items():
        if group not in groups_expected:
            continue
        extra = sorted(set(sd) - used[group])
        if extra:
            raise InputError(
                f"{origin} has tensors mbq's model does not have: {', '.join(extra[:6])}"
                + (" ..." if len(extra) > 6 else "")
            )
    for name, t in out.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise InputError(f"tensor {name} holds non-finite values (NaN or inf); the checkpoint is broken")
    return out


# ==================================================================================================
# 6. Normalisation statistics


_STAT_KEYS = ("action_mean", "action_std", "proprio_mean", "proprio_std")


def stats_from_file(path: str | os.PathLike) -> dict[str, list[float]]:
    """Read {action_mean, action_std, proprio_mean, proprio_std} (lists of floats) from a JSON file."""
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"stats file {p} not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"stats file {p} is not readable JSON ({e})") from None
    if isinstance(d, dict) and isinstance(d.get("stats"), dict):  # an mbq dataset's metadata block
        d = d["stats"]
    if not isinstance(d, dict):
        raise InputError(f"stats file {p} must hold a JSON object with {', '.join(_STAT_KEYS)}")
    missing = [k for k in _STAT_KEYS if k not in d]
    if missing:
        raise InputError(f"stats file {p} lacks {', '.join(missing)}")
    out: dict[str, list[float]] = {}
    for k in _STAT_KEYS:
        v = d[k]
        if not isinstance(v, list) or not v or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            raise InputError(f"stats file {p}: {k} must be a non-empty list of numbers, got {v!r}")
        if not all(math.isfinite(x) for x in v):
            raise InputError(f"stats file {p}: {k} holds a non-finite number")
        out[k] = [float(x) for x in v]
    for k in ("action_std", "proprio_std"):
        if any(x <= 0 for x in out[k]):
            raise InputError(f"stats file {p}: {k} must be positive")
    return out


def _tensor_file(path: Path) -> torch.Tensor:
    obj = safe_pickle.load_tensors(path)
    if not isinstance(obj, torch.Tensor):
        raise InputError(f"{path} holds a {type(obj).__name__}, expected one tensor")
    if not obj.is_floating_point() and obj.dtype not in (torch.int64, torch.int32, torch.int16):
        raise InputError(f"{path} holds a {obj.dtype} tensor, expected numbers")
    return obj.to(torch.float64)


def stats_from_dataset(folder: str | os.PathLike) -> dict[str, list[float]]:
    """Normalisation statistics from a DINO-WM dataset folder, as DINO-WM computes them.

    Reads states.pth (N, T, Ds) and actions.pth (N, T', Da) (and seq_lengths.pth (N,) if present: only
    the first seq_len steps of each trajectory count), all with the restricted unpickler, and returns the
    per-dimension mean and standard deviation (unbiased, torch.std's default) over every valid step.
    """
    d = Path(folder)
    if not d.is_dir():
        raise InputError(f"dataset folder {d} not found")
    files = {n: d / f"{n}.pth" for n in ("states", "actions")}
    for n, f in files.items():
        if not f.is_file():
            raise InputError(f"dataset folder {d} has no {n}.pth (DINO-WM's datasets hold states.pth and actions.pth)")
    states, actions = _tensor_file(files["states"]), _tensor_file(files["actions"])
    for n, t in (("states", states), ("actions", actions)):
        if t.ndim != 3:
            raise InputError(f"{files[n]} has shape {list(t.shape)}, expected (trajectories, steps, dims)")
        if not bool(torch.isfinite(t).all()):
            raise InputError(f"{files[n]} holds non-finite values")
    if states.shape[0] != actions.shape[0]:
        raise InputError(f"states.pth has {states.shape[0]} trajectories but actions.pth has {actions.shape[0]}")
    lengths = None
    if (d / "seq_lengths.pth").is_file():
        lengths = _tensor_file(d / "seq_lengths.pth").reshape(-1).long()
        if lengths.numel() != states.shape[0] or bool((lengths < 1).any()):
            raise InputError(f"{d / 'seq_lengths.pth'} does not give one positive length per trajectory")

    def mean_std(t: torch.Tensor, name: str) -> tuple[list[float], list[float]]:
        rows = t.reshape(-1, t.shape[-1]) if lengths is None else torch.cat(
            [t[i, : int(lengths[i])] for i in range(t.shape[0])], dim=0
        )
        if rows.shape[0] < 2:
            raise InputError(f"{name}: fewer than two steps; cannot compute a standard deviation")
        std = rows.std(dim=0)
        if bool((std <= 0).any()):
            raise InputError(f"{name}: a dimension is constant (std 0); cannot normalise it")
        return rows.mean(dim=0).tolist(), std.tolist()

    am, asd = mean_std(actions, "actions.pth")
    pm, psd = mean_std(states, "states.pth")
    return {"action_mean": am, "action_std": asd, "proprio_mean": pm, "proprio_std": psd}


# ==================================================================================================
# 7. The whole import


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """sha256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


@dataclass(frozen=True)
class ImportResult:
    """What `import_dinowm` wrote: the checkpoint folder, the weight hash and the provenance."""

    folder: Path
    weight_hash: str
    config: Any
    meta: dict[str, Any]
    param_counts: dict[str, dict[str, int]]
    check: dict[str, float]


def import_dinowm(
    run_dir: str | os.PathLike,
    dinov2_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    stats: dict[str, list[float]] | None = None,
    stats_source: str | None = None,
    name: str = "dinowm-import",
    device: str = "cpu",
    extra_dropped: tuple[str, ...] = (),
    progress: Callable[[str], None] | None = None,
) -> ImportResult:
    """Import a DINO-WM run folder as an mbq checkpoint in out_dir (model.safetensors + model.json).

    run_dir holds hydra.yaml and checkpoints/model_latest.pth; dinov2_path the encoder's weights.
    stats: normalisation statistics (stats_from_file / stats_from_dataset); required unless hydra.yaml
    says normalize_action: false (then the identity is used, as DINO-WM does). stats_source says where
    they came from (recorded). device: where the final smoke check (encode + one predicted step) runs.
    progress(message) is called at each step. Returns an ImportResult.
    """
    from mbq.model import Normalization, build_model, param_counts, save_checkpoint

    say = progress or (lambda _m: None)
    run = Path(run_dir)
    if not run.is_dir():
        raise InputError(f"run folder {run} not found")
    hydra_path, ckpt_path, dino_path = run / "hydra.yaml", run / CHECKPOINT_RELPATH, Path(dinov2_path)
    say(f"reading {hydra_path}")
    settings = read_hydra(hydra_path)
    if settings.normalize_action:
        if stats is None:
            raise InputError(
                "normalisation statistics are missing: DINO-WM checkpoints do not store them; give --stats FILE "
                "(JSON with action_mean, action_std, proprio_mean, proprio_std) or --dataset DIR (the training "
                "data folder with states.pth and actions.pth)"
            )
    elif stats is not None:
        raise ConfigError(
            f"{hydra_path} says normalize_action: false, so the run was trained on raw actions and states; "
            "drop --stats / --dataset"
        )
    from mbq.device import resolve_device

    device = str(resolve_device(device))
    world_of(settings, str(hydra_path))  # a world mbq does not have is refused before the checkpoint is read
    say(f"reading {ckpt_path} (restricted unpickler)")
    ckpt = read_checkpoint(ckpt_path, extra_dropped=extra_dropped)
    settings = _infer_dim_head(settings, ckpt)
    _check_module_attrs(ckpt, settings, str(ckpt_path))
    if settings.decoder is not None and "decoder" not in ckpt.modules:
        settings = replace(settings, decoder=None)
    say(f"reading {dino_path}")
    dinov2 = read_dinov2(dino_path)
    pw = ckpt.state_dict("proprio_encoder").get("patch_embed.weight")
    aw = ckpt.state_dict("action_encoder").get("patch_embed.weight")
    if pw is None or aw is None or pw.ndim != 3 or aw.ndim != 3:
        raise InputError(f"{ckpt_path}: proprio/action encoders lack a (emb, in, 1) patch_embed.weight")
    cfg = config_from_hydra(settings, dinov2=dinov2, proprio_dim=int(pw.shape[1]), action_in=int(aw.shape[1]), name=name)
    if stats is not None:
        for k, n in (("action", cfg.action_dim), ("proprio", cfg.proprio_dim)):
            if len(stats[f"{k}_mean"]) != n or len(stats[f"{k}_std"]) != n:
                raise InputError(
                    f"{k} statistics have {len(stats[f'{k}_mean'])} numbers, but the model's raw {k} has {n} "
                    "(give statistics per raw dimension, not per frameskip-stacked model action)"
                )
        norm = Normalization.from_dict(stats)
    else:
        norm = None
    say("checking tensor shapes")
    expected = build_model(cfg, device="meta").state_dict()
    weights = map_weights(expected, ckpt, dinov2, ckpt_name=ckpt_path.name, dinov2_name=dino_path.name)
    say("building the mbq model")
    model = build_model(cfg, device="cpu", norm=norm)
    model.load_state_dict(weights, strict=True)
    model.eval()
    check = _smoke_check(model, device)
    say("hashing the source files")
    files = {
        "hydra.yaml": {"path": str(hydra_path.resolve()), "sha256": sha256_file(hydra_path)},
        str(CHECKPOINT_RELPATH): {"path": str(ckpt_path.resolve()), "sha256": sha256_file(ckpt_path)},
        "dinov2": {"path": str(dino_path.resolve()), "sha256": sha256_file(dino_path)},
    }
    provenance = {
        "importer": "mbq import dinowm",
        "importer_version": __version__,
        "imported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "run_dir": str(run.resolve()),
        "files": files,
        "epoch": ckpt.epoch,
        "hydra": settings.summary(),
        "dropped": ckpt.dropped,
        "ignored_keys": ckpt.other_keys,
        "normalization_source": stats_source if stats is not None else "identity (hydra.yaml normalize_action: false)",
        "notes": _notes(settings),
    }
    say(f"writing {out_dir}")
    folder = save_checkpoint(model, out_dir, extra={"name": name, "source": "dinowm", "provenance": provenance})
    meta = dict(model.info)
    return ImportResult(folder, str(meta["weight_hash"]), cfg, meta, param_counts(model), check)


def _notes(settings: HydraSettings) -> list[str]:
    notes = []
    if settings.decoder is not None and settings.decoder.get("quantize"):
        notes.append("the run's VQ-VAE decoder had quantisation on; mbq's decoder runs without it (visualisation only)")
    if settings.decoder is None:
        notes.append("the run has no decoder; the imported model cannot draw pictures")
    return notes


def _smoke_check(model: Any, device: str) -> dict[str, float]:
    """Encode one blank frame and predict one step on `device`; the outputs must be finite."""
    dev = torch.device(device)
    m = model.to(dev)
    t0 = time.perf_counter()
    with torch.no_grad():
        img = torch.full((1, m.img_size, m.img_size, 3), 255, dtype=torch.uint8, device=dev)
        z = m.encode(img, torch.zeros(1, m.config.proprio_dim, device=dev))
        out = m.rollout(z, torch.zeros(1, 1, m.config.model_action_dim, device=dev))
    dt = time.perf_counter() - t0
    model.to("cpu")
    if not (bool(torch.isfinite(out.visual).all()) and bool(torch.isfinite(out.proprio).all())):
        raise IntegrityError("the imported model predicts non-finite values on a blank frame; the weights are broken")
    return {"device": str(dev), "encode_and_step_s": dt}
