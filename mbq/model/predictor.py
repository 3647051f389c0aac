"""DINO-WM's ViT predictor, with DINO-WM's state-dict names.

pos_embedding, transformer.layers.{i}.0.{norm, to_qkv, to_out.0}, transformer.layers.{i}.1.net.{0,1,4},
transformer.norm. Differences from the original that do not change the function: the frame-block-causal
mask is a non-persistent buffer (the original pins a plain tensor to CUDA), attention runs through
scaled_dot_product_attention, a single frame skips the mask altogether (it would allow everything), and
in CPU inference the MLP's Linear + GELU run as one fused call (mbq.model.fused).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mbq.model.config import PredictorConfig
from mbq.model.fused import linear_act


def frame_causal_mask(num_patches: int, num_frames: int) -> torch.Tensor:
    """(F*P, F*P) bool, True where attention is allowed: a token of frame i sees all of frames 0..i."""
    frame = torch.arange(num_frames).repeat_interleave(num_patches)
    return frame[None, :] <= frame[:, None]


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int, dim_head: int, dropout: float):
        super().__init__()
        inner = heads * dim_head
        self.heads, self.dim_head, self.dropout = heads, dim_head, dropout
        self.norm = nn.LayerNorm(dim)
        self.to_qkv = nn.Linear(dim, inner * 3, bias=False)
        self.to_out = nn.Sequential(nn.Linear(inner, dim), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        B, N, _ = x.shape
        qkv = self.to_qkv(self.norm(x)).reshape(B, N, 3, self.heads, self.dim_head).permute(2, 0, 3, 1, 4)
        p = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=mask, dropout_p=p)
        return self.to_out(out.transpose(1, 2).reshape(B, N, self.heads * self.dim_head))


class FeedForward(nn.Module):
    def __init__(self, dim: int, hidden: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim),
            nn.Dropout(dropout),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # self.net's order, with Linear + GELU fused where mbq.model.fused allows (same function)
        norm, fc1, act, drop1, fc2, drop2 = self.net
        return drop2(fc2(drop1(linear_act(norm(x), fc1, act))))


class Transformer(nn.Module):
    def __init__(self, dim: int, cfg: PredictorConfig):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.layers = nn.ModuleList(
            nn.ModuleList([
                Attention(dim, cfg.heads, cfg.dim_head, cfg.dropout),
                FeedForward(dim, cfg.mlp_dim, cfg.dropout),
            ])
            for _ in range(cfg.depth)
        )

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        for attn, ff in self.layers:
            x = attn(x, mask) + x
            x = ff(x) + x
        return self.norm(x)


class ViTPredictor(nn.Module):
    """Predicts next-frame tokens from a window of frames.

    forward(x): x (B, F*P, D) with F <= num_frames frames of P tokens each, time-major; returns the same
    shape, where the tokens of frame i are the prediction of frame i + 1 (from frames 0..i only).
    """

    def __init__(self, num_patches: int, num_frames: int, dim: int, cfg: PredictorConfig):
        super().__init__()
        self.num_patches, self.num_frames = num_patches, num_frames
        self.pos_embedding = nn.Parameter(torch.randn(1, num_frames * num_patches, dim))
        self.dropout = nn.Dropout(cfg.emb_dropout)
        self.transformer = Transformer(dim, cfg)
        self.register_buffer("attn_mask", frame_causal_mask(num_patches, num_frames), persistent=False)
        if not self.pos_embedding.is_meta:
            for m in self.modules():
                if isinstance(m, nn.Linear):
                    nn.init.trunc_normal_(m.weight, std=0.02)
                    if m.bias is not None:
                        nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = x.shape[1]
        x = self.dropout(x + self.pos_embedding[:, :n])
        mask = None if n <= self.num_patches else self.attn_mask[:n, :n]
        return self.transformer(x, mask)
