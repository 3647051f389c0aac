"""World-model configurations: frozen dataclasses, checked on construction, round-tripping to JSON.

Four presets (see PRESETS):

- ``tiny``: for tests; builds and trains end to end in seconds.
- ``wall-dino``: the CPU default that mbq ships trained (mbq/assets/default): wall-small's shape,
  its encoder pretrained by self-distillation on a generic corpus.
- ``wall-small``: the previous default (encoder pretrained by masked-pixel reconstruction on the
  task's frames), kept so that its recipe stays reproducible.
- ``pusht-small``: the PushT model mbq ships trained (mbq/assets/pusht): wall-dino's encoder and
  predictor widths at 64 px with patch 16 (16 patches), a 4-number proprio, task ``pusht``.
- ``pusht-tiny``: for tests; the PushT path end to end in seconds.
- ``dinowm``: the full DINO-WM Wall shape (DINOv2 ViT-S/14 at 196 px, predictor width 404, depth 6,
  16 x 64 heads, MLP 2048, num_hist 1, the VQ-VAE-shaped decoder). Build it on the meta device to count
  or size it without allocating memory.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from mbq.errors import ConfigError, UnknownNameError

CONFIG_VERSION = 1


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


@dataclass(frozen=True)
class EncoderConfig:
    """A DINOv2-style ViT encoder.

    pos_grid is the side of the stored position-embedding grid (37 for DINOv2 ViT-S/14, trained at
    518 px); it is interpolated to img_size // patch_size at run time, as DINOv2 does. None means the
    stored grid already is the run-time grid (no interpolation).
    """

    img_size: int = 32
    patch_size: int = 8
    dim: int = 48
    depth: int = 12
    heads: int = 3
    mlp_ratio: float = 4.0
    pos_grid: int | None = None
    layerscale_init: float = 0.1
    ln_eps: float = 1e-6

    def __post_init__(self) -> None:
        _check(self.img_size > 0 and self.patch_size > 0, "encoder img_size and patch_size must be positive")
        _check(self.img_size % self.patch_size == 0, "encoder img_size must be a multiple of patch_size")
        _check(self.depth >= 1 and self.dim >= 1 and self.heads >= 1, "encoder depth, dim, heads must be >= 1")
        _check(self.dim % self.heads == 0, "encoder dim must be divisible by heads")
        _check(self.mlp_ratio > 0, "encoder mlp_ratio must be positive")
        _check(self.pos_grid is None or self.pos_grid >= 1, "encoder pos_grid must be >= 1 or null")

    @property
    def grid(self) -> int:
        """Patches per side at img_size."""
        return self.img_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid * self.grid

    @property
    def mlp_dim(self) -> int:
        return int(self.dim * self.mlp_ratio)


@dataclass(frozen=True)
class PredictorConfig:
    """The DINO-WM ViT predictor (pre-norm, to_qkv without bias, GELU MLP, frame-causal mask)."""

    depth: int = 6
    heads: int = 4
    dim_head: int = 16
    mlp_dim: int = 136
    dropout: float = 0.0
    emb_dropout: float = 0.0

    def __post_init__(self) -> None:
        _check(self.depth >= 1 and self.heads >= 1 and self.dim_head >= 1, "predictor depth, heads, dim_head >= 1")
        _check(self.mlp_dim >= 1, "predictor mlp_dim must be >= 1")
        _check(0.0 <= self.dropout < 1.0 and 0.0 <= self.emb_dropout < 1.0, "predictor dropout must be in [0, 1)")


@dataclass(frozen=True)
class DecoderConfig:
    """Visualisation decoder: ``conv`` (small, for CPU presets) or ``vqvae`` (DINO-WM's VQ-VAE shape,
    quantisation off, with its unused codebook buffers)."""

    kind: str = "conv"
    channels: int = 64  # conv: width of the first stage; vqvae: the trunk width (384)
    res_blocks: int = 4  # vqvae only
    res_channels: int = 128  # vqvae only
    n_embed: int = 2048  # vqvae only: codebook size kept in the state dict

    def __post_init__(self) -> None:
        _check(self.kind in ("conv", "vqvae"), f"decoder kind must be 'conv' or 'vqvae', not {self.kind!r}")
        _check(self.channels >= 1 and self.res_blocks >= 0 and self.res_channels >= 1, "decoder sizes must be >= 1")


@dataclass(frozen=True)
class ModelConfig:
    """A whole DINO-WM-style world model.

    Each predictor token is [visual (encoder.dim) | proprio embedding | action embedding]; one model
    action is ``frameskip`` raw env actions of ``action_dim`` numbers, concatenated time-major.
    """

    name: str = "custom"
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    decoder: DecoderConfig | None = field(default_factory=DecoderConfig)
    proprio_dim: int = 2
    proprio_emb_dim: int = 10
    action_dim: int = 2
    action_emb_dim: int = 10
    frameskip: int = 5
    num_hist: int = 1
    task: str = "wall"

    def __post_init__(self) -> None:
        _check(isinstance(self.task, str) and bool(self.task), "task must be a task name such as 'wall' or 'pusht'")
        _check(self.proprio_dim >= 1 and self.proprio_emb_dim >= 1, "proprio dims must be >= 1")
        _check(self.action_dim >= 1 and self.action_emb_dim >= 1, "action dims must be >= 1")
        _check(self.frameskip >= 1, "frameskip must be >= 1")
        _check(self.num_hist >= 1, "num_hist must be >= 1")

    @property
    def img_size(self) -> int:
        return self.encoder.img_size

    @property
    def num_patches(self) -> int:
        return self.encoder.num_patches

    @property
    def visual_dim(self) -> int:
        return self.encoder.dim

    @property
    def token_dim(self) -> int:
        """Predictor width: visual + proprio embedding + action embedding."""
        return self.encoder.dim + self.proprio_emb_dim + self.action_emb_dim

    @property
    def model_action_dim(self) -> int:
        """Numbers in one model action (frameskip * action_dim; 10 for Wall)."""
        return self.frameskip * self.action_dim

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict with a format version."""
        d = asdict(self)
        if d["task"] == "wall":
            del d["task"]
        d["version"] = CONFIG_VERSION
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        """Inverse of to_dict; unknown keys or a newer version raise ConfigError."""
        if not isinstance(d, dict):
            raise ConfigError("model config must be a JSON object")
        d = dict(d)
        version = d.pop("version", CONFIG_VERSION)
        if not isinstance(version, int) or version > CONFIG_VERSION:
            raise ConfigError(f"model config version {version!r} is newer than this mbq understands ({CONFIG_VERSION})")
        try:
            enc = _sub(EncoderConfig, d.pop("encoder", {}))
            pred = _sub(PredictorConfig, d.pop("predictor", {}))
            dec_d = d.pop("decoder", None)
            dec = None if dec_d is None else _sub(DecoderConfig, dec_d)
            return _sub(cls, d, encoder=enc, predictor=pred, decoder=dec)
        except TypeError as e:
            raise ConfigError(f"malformed model config: {e}") from None


def _sub(cls, d: dict[str, Any], **extra):
    if not isinstance(d, dict):
        raise ConfigError(f"{cls.__name__} must be a JSON object")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} field(s): {', '.join(unknown)}")
    return cls(**d, **extra)


# The CPU default. Encoder: 12 blocks (so 25/50/75 % retention keeps 3/6/9 blocks) of width 48.
# Predictor: width 48 + 10 + 10 = 68, depth 6, 4 heads of 16, MLP 4x; encoder and predictor hold
# nearly equal Linear weight counts (331,776 vs 326,400; DINO-WM: 21.2 M vs 19.9 M). The predictor is
# the planner's hot path (300 samples x 10 episodes x horizon), so it is kept this lean.
WALL_SMALL = ModelConfig(
    name="wall-small",
    encoder=EncoderConfig(img_size=32, patch_size=8, dim=48, depth=12, heads=3, mlp_ratio=4.0),
    predictor=PredictorConfig(depth=6, heads=4, dim_head=16, mlp_dim=272, dropout=0.0),
    decoder=DecoderConfig(kind="conv", channels=64),
)

# The shipped default (issue 16): wall-small's shape (so planning costs the same), with an encoder
# pretrained by self-distillation on a generic corpus (mbq.model.pretrain). LayerScale starts at 1.0,
# not DINOv2's 1e-5: DINOv2 trains for hundreds of thousands of steps, this encoder for a few hundred
# on a CPU, and blocks that start at 1e-5 of the residual stream stay a small part of the encoder's
# output over so short a run (the masked-pixel default's did: 6 % of its output).
WALL_DINO = ModelConfig(
    name="wall-dino",
    encoder=EncoderConfig(img_size=32, patch_size=8, dim=48, depth=12, heads=3, mlp_ratio=4.0, layerscale_init=1.0),
    predictor=PredictorConfig(depth=6, heads=4, dim_head=16, mlp_dim=272, dropout=0.0),
    decoder=DecoderConfig(kind="conv", channels=64),
)

TINY = ModelConfig(
    name="tiny",
    encoder=EncoderConfig(img_size=16, patch_size=8, dim=16, depth=2, heads=2, mlp_ratio=2.0),
    predictor=PredictorConfig(depth=2, heads=2, dim_head=8, mlp_dim=32, dropout=0.0),
    decoder=DecoderConfig(kind="conv", channels=8),
)

# DINO-WM's released Wall checkpoint: DINOv2 ViT-S/14 (pos_embed stored at 37 x 37 + 1 = 1370 tokens,
# interpolated to 14 x 14 at 196 px), predictor 404 wide, VQ-VAE decoder with quantisation off.
DINOWM = ModelConfig(
    name="dinowm",
    encoder=EncoderConfig(
        img_size=196, patch_size=14, dim=384, depth=12, heads=6, mlp_ratio=4.0, pos_grid=37, layerscale_init=1e-5
    ),
    predictor=PredictorConfig(depth=6, heads=16, dim_head=64, mlp_dim=2048, dropout=0.1, emb_dropout=0.0),
    decoder=DecoderConfig(kind="vqvae", channels=384, res_blocks=4, res_channels=128, n_embed=2048),
)

# PushT (issue 21), DINO-WM's second world. Its layout is DINO-WM's for PushT: visual tokens, a
# 4-number proprio (agent x, y, vx, vy = state[0, 1, 5, 6]) and the action embedding (frameskip 5
# relative actions, 10 numbers) tiled onto every patch. Deliberate differences, for the CPU:
# - 64 px images (the original: 224 px) with patch 16, so 16 patches as for the Wall at 32 px / patch 8
#   and the same planning cost per rollout; at 64 px the agent's disk is 3.75 px across and the T's bar
#   15 x 3.75 px;
# - num_hist 1 (the original's PushT training uses 3): one frame with the proprio is the whole state
#   here (the block keeps no velocity between physics steps, damping 0; the agent's velocity is in the
#   proprio), and three frames of history would make every rollout about 2.4 times as expensive under
#   the `pusht` budget's 30 CEM steps. The encoder and predictor keep wall-dino's widths, so they hold
#   nearly equal Linear weight counts (331,776 vs 326,400) and 12 encoder blocks for the retention ladder.
PUSHT_SMALL = ModelConfig(
    name="pusht-small",
    encoder=EncoderConfig(img_size=64, patch_size=16, dim=48, depth=12, heads=3, mlp_ratio=4.0, layerscale_init=1.0),
    predictor=PredictorConfig(depth=6, heads=4, dim_head=16, mlp_dim=272, dropout=0.0),
    decoder=DecoderConfig(kind="conv", channels=64),
    proprio_dim=4,
    task="pusht",
)

PUSHT_TINY = ModelConfig(
    name="pusht-tiny",
    encoder=EncoderConfig(img_size=16, patch_size=8, dim=16, depth=2, heads=2, mlp_ratio=2.0, layerscale_init=1.0),
    predictor=PredictorConfig(depth=2, heads=2, dim_head=8, mlp_dim=32, dropout=0.0),
    decoder=DecoderConfig(kind="conv", channels=8),
    proprio_dim=4,
    task="pusht",
)

PRESETS: dict[str, ModelConfig] = {c.name: c for c in (TINY, WALL_DINO, WALL_SMALL, DINOWM, PUSHT_SMALL, PUSHT_TINY)}


def get_preset(name: str) -> ModelConfig:
    """The preset called `name`; UnknownNameError lists the valid ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise UnknownNameError("model preset", name, sorted(PRESETS)) from None


__all__ = [
    "CONFIG_VERSION",
    "DecoderConfig",
    "EncoderConfig",
    "ModelConfig",
    "PRESETS",
    "PredictorConfig",
    "get_preset",
]
