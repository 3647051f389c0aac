"""DINO-WM-style world models: configurations, the network, checkpoints and training.

Contract names (others code against these):

- `build_model(preset_or_config, device="cpu", seed=0)` -> WorldModelNet (device="meta" to size it)
- `load_model(ref="default", device="cpu")` -> WorldModelNet in eval mode ('default' = the shipped Wall
  model, 'pusht' = the shipped PushT model; `SHIPPED_MODELS`, `shipped_model_path(name)`)
- `save_checkpoint(model, out_dir, ...)`, `load_checkpoint(path)`, `read_metadata(path)`,
  `weight_hash(state_dict)`, `default_model_path()`
- `ModelConfig` / `EncoderConfig` / `PredictorConfig` / `DecoderConfig`, `PRESETS`, `get_preset`
- `WorldModelNet` (implements mbq.plan.protocol.WorldModel), `Normalization`, `param_counts`, `GROUPS`
- training: `mbq.model.train.train_world_model`, `TrainConfig`, `TRAIN_PRESETS` (imported lazily
  there, since training is not needed to plan)
"""

from mbq.model.checkpoint import (
    SHIPPED_MODELS,
    build_model,
    default_model_path,
    load_checkpoint,
    load_model,
    read_metadata,
    save_checkpoint,
    shipped_model_path,
    weight_hash,
)
from mbq.model.config import PRESETS, DecoderConfig, EncoderConfig, ModelConfig, PredictorConfig, get_preset
from mbq.model.world import GROUPS, Normalization, WorldModelNet, param_counts

__all__ = [
    "GROUPS",
    "PRESETS",
    "DecoderConfig",
    "EncoderConfig",
    "ModelConfig",
    "Normalization",
    "PredictorConfig",
    "SHIPPED_MODELS",
    "WorldModelNet",
    "build_model",
    "default_model_path",
    "get_preset",
    "load_checkpoint",
    "load_model",
    "param_counts",
    "read_metadata",
    "save_checkpoint",
    "shipped_model_path",
    "weight_hash",
]
