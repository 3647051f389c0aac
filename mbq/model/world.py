"""WorldModelNet: encoder + proprio/action encoders + predictor (+ decoder), implementing the planner's
WorldModel protocol (mbq.plan.protocol).

Submodule names are the groups everyone else keys on: ``encoder.``, ``predictor.``,
``proprio_encoder.``, ``action_encoder.``, ``decoder.``. The state dict holds exactly the parameters
and buffers of a DINO-WM checkpoint of the same shape; normalisation statistics are non-persistent
buffers filled from the checkpoint's JSON sidecar.

Shapes: B batch, T frames, P patches, Dv visual width, Dp proprio embedding, Da action embedding,
A = frameskip * action_dim (10 for Wall).
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from mbq.errors import ConfigError, InputError
from mbq.model.config import ModelConfig
from mbq.model.decoder import build_decoder
from mbq.model.embed import ProprioceptiveEmbedding
from mbq.model.predictor import ViTPredictor
from mbq.model.rowblocks import MIN_BLOCK_ROWS, block_bounds, device_rows, is_small, map_blocks, rows_per_block, single_threaded
from mbq.model.vit import DinoViT
from mbq.plan.protocol import Latent


@dataclass(frozen=True)
class Normalization:
    """Z-score statistics of the training set, per raw dimension (2 numbers each for Wall).

    Model actions are the frameskip raw actions, each z-scored with action_mean/std, concatenated
    time-major; proprio is z-scored before the proprio encoder.
    """

    action_mean: tuple[float, ...]
    action_std: tuple[float, ...]
    proprio_mean: tuple[float, ...]
    proprio_std: tuple[float, ...]

    def __post_init__(self) -> None:
        for name in ("action_mean", "action_std", "proprio_mean", "proprio_std"):
            vals = getattr(self, name)
            object.__setattr__(self, name, tuple(float(v) for v in vals))
            if not all(v == v and abs(v) != float("inf") for v in getattr(self, name)):
                raise ConfigError(f"normalisation {name} has a non-finite value")
        if any(s <= 0 for s in self.action_std + self.proprio_std):
            raise ConfigError("normalisation standard deviations must be positive")
        if len(self.action_mean) != len(self.action_std) or len(self.proprio_mean) != len(self.proprio_std):
            raise ConfigError("normalisation means and standard deviations differ in length")

    @classmethod
    def identity(cls, cfg: ModelConfig) -> "Normalization":
        return cls((0.0,) * cfg.action_dim, (1.0,) * cfg.action_dim, (0.0,) * cfg.proprio_dim, (1.0,) * cfg.proprio_dim)

    def to_dict(self) -> dict[str, list[float]]:
        return {k: list(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Normalization":
        try:
            return cls(**{k: tuple(d[k]) for k in ("action_mean", "action_std", "proprio_mean", "proprio_std")})
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"malformed normalisation statistics: {e}") from None


class WorldModelNet(nn.Module):
    """A DINO-WM-style world model; see the module docstring for names and shapes.

    compute_precision: "fp32" (every shipped variant), or "bf16"/"fp16" for a variant planned under
    torch autocast (`<variant>@bf16`, set by mbq.quant.apply_variant): `encode` and `rollout` then run
    under autocast on the model's device and hand back float32 latents.
    """

    compute_precision = "fp32"

    def __init__(self, cfg: ModelConfig, norm: Normalization | None = None):
        super().__init__()
        self.config = cfg
        self.frameskip = cfg.frameskip
        self.action_dim = cfg.action_dim
        self.img_size = cfg.img_size
        self.num_hist = cfg.num_hist
        self.encoder = DinoViT(cfg.encoder)
        self.proprio_encoder = ProprioceptiveEmbedding(cfg.proprio_dim, cfg.proprio_emb_dim)
        self.action_encoder = ProprioceptiveEmbedding(cfg.model_action_dim, cfg.action_emb_dim)
        self.predictor = ViTPredictor(cfg.num_patches, cfg.num_hist, cfg.token_dim, cfg.predictor)
        self.decoder = None if cfg.decoder is None else build_decoder(cfg.visual_dim, cfg.encoder.patch_size, cfg.decoder)
        norm = norm or Normalization.identity(cfg)
        for name in ("action_mean", "action_std", "proprio_mean", "proprio_std"):
            self.register_buffer(name, torch.tensor(getattr(norm, name), dtype=torch.float32), persistent=False)
        # Checkpoint metadata (seed, dataset hash, metrics, weight hash); filled by load/save.
        self.info: dict[str, Any] = {}

    # ----- normalisation ------------------------------------------------------------------------------
    @property
    def normalization(self) -> Normalization:
        """The statistics currently held by the model."""
        t = lambda x: tuple(x.detach().cpu().tolist())  # noqa: E731
        return Normalization(t(self.action_mean), t(self.action_std), t(self.proprio_mean), t(self.proprio_std))

    def set_normalization(self, norm: Normalization) -> None:
        """Replace the statistics (keeps device and dtype of the buffers)."""
        for name in ("action_mean", "action_std", "proprio_mean", "proprio_std"):
            buf = getattr(self, name)
            buf.copy_(torch.tensor(getattr(norm, name), dtype=buf.dtype, device=buf.device))

    def normalize_actions(self, raw: torch.Tensor) -> torch.Tensor:
        """(B, H * frameskip, action_dim) raw env actions -> (B, H, A) normalised model actions."""
        B, n, d = raw.shape
        if n % self.frameskip or d != self.action_dim:
            raise InputError(f"raw actions of shape {tuple(raw.shape)} do not group into frameskip {self.frameskip}")
        z = (raw - self.action_mean) / self.action_std
        return z.reshape(B, n // self.frameskip, self.frameskip * d)

    def denormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, H, A) normalised model actions -> (B, H * frameskip, action_dim) raw env actions."""
        B, H, _ = actions.shape
        raw = actions.reshape(B, H * self.frameskip, self.action_dim)
        return raw * self.action_std + self.action_mean

    def normalize_proprio(self, proprio: torch.Tensor) -> torch.Tensor:
        """(..., proprio_dim) raw -> z-scored."""
        return (proprio - self.proprio_mean) / self.proprio_std

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.compute_precision == "fp32":
            return contextlib.nullcontext()
        from mbq.device import precision_dtype

        return torch.autocast(self.encoder.pos_embed.device.type, dtype=precision_dtype(self.compute_precision))

    def _float32(self, z: Latent) -> Latent:
        if self.compute_precision == "fp32":
            return z
        return Latent(z.visual.float(), z.proprio.float())

    # ----- encoding -----------------------------------------------------------------------------------
    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 -> (B, 3, H, W) float in [-1, 1] (DINO-WM's mean 0.5, std 0.5)."""
        if images.ndim != 4 or images.shape[-1] != 3 or images.shape[1] != self.img_size or images.shape[2] != self.img_size:
            raise InputError(
                f"images must be (B, {self.img_size}, {self.img_size}, 3) uint8, got {tuple(images.shape)}"
            )
        p = self.encoder.pos_embed
        x = images.to(p.device).permute(0, 3, 1, 2).to(p.dtype)
        return x * (2.0 / 255.0) - 1.0

    def encode_visual(self, images: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 -> (B, P, Dv) patch features."""
        return self.encoder(self.preprocess(images))

    def encode_proprio(self, proprio: torch.Tensor) -> torch.Tensor:
        """(B, T, proprio_dim) raw -> (B, T, Dp)."""
        p = self.proprio_encoder.patch_embed.weight
        return self.proprio_encoder(self.normalize_proprio(proprio.to(p.device, torch.float32)).to(p.dtype))

    def encode(self, images: torch.Tensor, proprio: torch.Tensor) -> Latent:
        """images (B, H, W, 3) uint8 at img_size, proprio (B, 2) raw -> Latent with T = 1."""
        if proprio.ndim != 2 or proprio.shape[0] != images.shape[0]:
            raise InputError(f"proprio must be (B, {self.config.proprio_dim}), got {tuple(proprio.shape)}")
        small = images.device.type == "cpu" and not torch.is_grad_enabled() and is_small(
            images.shape[0] * (self.config.num_patches + 1)
        )
        with single_threaded() if small else contextlib.nullcontext(), self._autocast():
            vis = self.encode_visual(images)
            prop = self.encode_proprio(proprio[:, None])
        return self._float32(Latent(vis[:, None], prop))

    # ----- prediction ---------------------------------------------------------------------------------
    def tokens(self, visual: torch.Tensor, proprio_emb: torch.Tensor, action_emb: torch.Tensor) -> torch.Tensor:
        """Tile proprio and action embeddings onto every patch: (B,T,P,Dv),(B,T,Dp),(B,T,Da) -> (B,T,P,D)."""
        B, T, P, _ = visual.shape
        return torch.cat(
            [visual, proprio_emb[:, :, None].expand(B, T, P, -1), action_emb[:, :, None].expand(B, T, P, -1)], dim=-1
        )

    def predict(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, T, P, D) tokens of T <= num_hist frames -> (B, T, P, D): frame i's next-frame prediction."""
        B, T, P, D = tokens.shape
        return self.predictor(tokens.reshape(B, T * P, D)).reshape(B, T, P, D)

    def rollout(self, z0: Latent, actions: torch.Tensor) -> Latent:
        """Predict forward from z0 under normalised model actions, as DINO-WM's rollout does.

        z0: Latent with T0 >= 1 frames; actions: (B, H, A) normalised. Returns a Latent with H + 1 frames:
        z0's last frame, then the state after each action. Action i is embedded onto frame i (z0's last
        frame for i = 0, else the predicted frame, whose predicted action features are overwritten).
        Earlier frames of z0 (when T0 > 1) carry the embedding of the zero (mean) action.

        Without autograd, a large batch runs in blocks of sequences (mbq.model.rowblocks): on the CPU
        cache-sized ones spread over torch's thread count, every row's result the same as in one batch;
        on a GPU blocks of exactly `rows_per_call(H)` rows (the last one padded), so every kernel sees
        the same shape whatever the batch, and the memory of one block stays within the device's limit.
        """
        with self._autocast():
            return self._float32(self._rollout_blocked(z0, actions))

    def rollout_row_bytes(self, horizon: int) -> int:
        """An upper estimate of the memory one sequence of a `horizon`-step rollout takes (bytes, fp32):
        its output frames and one predictor step's activations (tokens x (width x 8 + MLP x 2 + qkv),
        plus the attention scores where the frame mask keeps the fused kernels from avoiding them)."""
        cfg = self.config
        P, D, pc = cfg.num_patches, cfg.token_dim, cfg.predictor
        tokens = P * self.num_hist
        inner = pc.heads * pc.dim_head
        out = (horizon + 1) * P * (cfg.visual_dim + cfg.proprio_emb_dim)
        act = tokens * (8 * D + 2 * pc.mlp_dim + 4 * inner)
        scores = 2 * pc.heads * tokens * tokens if self.num_hist > 1 else 0
        return 4 * (out + act + scores)

    def rows_per_call(self, horizon: int) -> int | None:
        """Sequences per model call within the memory limit on this model's device
        (`mbq.model.rowblocks.device_rows`); None on the CPU without an explicit --max-memory."""
        return device_rows(self.rollout_row_bytes(horizon), self.encoder.pos_embed.device)

    def _rollout_blocked(self, z0: Latent, actions: torch.Tensor) -> Latent:
        B, H = actions.shape[0], actions.shape[1]
        if torch.is_grad_enabled():
            return self._rollout_batch(z0, actions)
        tokens = z0.visual.shape[2] * self.num_hist
        on_cpu = actions.device.type == "cpu"
        if not on_cpu:
            rows = rows_per_block(tokens, False)
            limit = self.rows_per_call(H)
            if limit is not None:
                rows = max(MIN_BLOCK_ROWS, min(rows, limit) // MIN_BLOCK_ROWS * MIN_BLOCK_ROWS)
            return self._rollout_fixed_rows(z0, actions, rows)
        blocks = block_bounds(B, rows_per_block(tokens, on_cpu))
        if len(blocks) == 1:
            if is_small(B * tokens):
                with single_threaded():
                    return self._rollout_batch(z0, actions)
            return self._rollout_batch(z0, actions)
        parts = map_blocks(
            lambda lo, hi: self._rollout_batch(Latent(z0.visual[lo:hi], z0.proprio[lo:hi]), actions[lo:hi]), blocks
        )
        return Latent(torch.cat([p.visual for p in parts]), torch.cat([p.proprio for p in parts]))

    def _rollout_fixed_rows(self, z0: Latent, actions: torch.Tensor, rows: int) -> Latent:
        """Blocks of exactly `rows` sequences (the last padded with copies of its last row, cut back)."""
        B = actions.shape[0]
        parts = []
        for lo in range(0, B, rows):
            hi = min(B, lo + rows)
            v, p, a = z0.visual[lo:hi], z0.proprio[lo:hi], actions[lo:hi]
            pad = rows - (hi - lo)
            if pad:
                grow = lambda t: torch.cat([t, t[-1:].expand(pad, *t.shape[1:])])  # noqa: E731
                v, p, a = grow(v), grow(p), grow(a)
            out = self._rollout_batch(Latent(v, p), a)
            parts.append(Latent(out.visual[: hi - lo], out.proprio[: hi - lo]))
        if len(parts) == 1:
            return parts[0]
        return Latent(torch.cat([p.visual for p in parts]), torch.cat([p.proprio for p in parts]))

    def _rollout_batch(self, z0: Latent, actions: torch.Tensor) -> Latent:
        """`rollout` of the whole batch at once (any device, autograd allowed)."""
        B, H, _ = actions.shape
        T0, P = z0.visual.shape[1], z0.visual.shape[2]
        Dv, Dp = self.config.visual_dim, self.config.proprio_emb_dim
        hist = min(self.num_hist, T0)
        act = self.action_encoder(actions.to(z0.visual.dtype))  # (B, H, Da)
        if hist > 1:
            zero = self.action_encoder(actions.new_zeros(B, hist - 1, actions.shape[-1]).to(act.dtype))
            hist_act = torch.cat([zero, act[:, :1]], dim=1)
        else:
            hist_act = act[:, :1]
        window = self.tokens(z0.visual[:, -hist:], z0.proprio[:, -hist:], hist_act).flatten(1, 2)
        vis_out, prop_out = [z0.visual[:, -1]], [z0.proprio[:, -1]]
        max_tokens = self.num_hist * P
        predict = self.predictor
        if not torch.is_grad_enabled() and not self.training:
            from mbq.kernels.compiled import compiled_predictor  # opt-in: MBQ_COMPILE

            predict = compiled_predictor(self.predictor) or predict
        for t in range(H):
            y = predict(window)[:, -P:]  # the prediction made by the last frame
            vis_out.append(y[..., :Dv])
            prop_out.append(y[:, 0, Dv : Dv + Dp])
            if t + 1 < H:
                nxt = torch.cat([y[..., : Dv + Dp], act[:, t + 1, None].expand(B, P, -1)], dim=-1)
                window = nxt if max_tokens == P else torch.cat([window, nxt], dim=1)[:, -max_tokens:]
        return Latent(torch.stack(vis_out, dim=1), torch.stack(prop_out, dim=1))

    # ----- pictures -----------------------------------------------------------------------------------
    def decode(self, visual: torch.Tensor) -> torch.Tensor:
        """(N, P, Dv) patch features -> (N, H, W, 3) uint8 pictures (needs a decoder)."""
        if self.decoder is None:
            raise ConfigError("this model has no decoder")
        x = self.decoder(visual)
        return ((x.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).permute(0, 2, 3, 1)


GROUPS = ("encoder", "predictor", "proprio_encoder", "action_encoder", "decoder")


def param_counts(model: nn.Module) -> dict[str, dict[str, int]]:
    """Per group: state-dict values ('values'), parameters ('params') and Linear weights ('linear').

    Works on the meta device (counts shapes only).
    """
    out = {g: {"values": 0, "params": 0, "linear": 0} for g in GROUPS}
    for name, t in model.state_dict().items():
        g = name.split(".", 1)[0]
        if g in out:
            out[g]["values"] += t.numel()
    for name, p in model.named_parameters():
        g = name.split(".", 1)[0]
        if g in out:
            out[g]["params"] += p.numel()
    for name, m in model.named_modules():
        if isinstance(m, nn.Linear):
            g = name.split(".", 1)[0]
            if g in out:
                out[g]["linear"] += m.weight.numel()
    return out
