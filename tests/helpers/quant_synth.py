"""A small synthetic stand-in with WorldModelNet's submodule names, for the quantization tests.

Used only where the real model would add nothing; the dinowm-shape tests use mbq.model when present.
"""

from __future__ import annotations

import torch
from torch import nn


class _Block(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(d)
        self.attn = nn.Module()
        self.attn.qkv = nn.Linear(d, 3 * d)
        self.attn.proj = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d)
        self.mlp = nn.Module()
        self.mlp.fc1 = nn.Linear(d, 4 * d)
        self.mlp.fc2 = nn.Linear(4 * d, d)


class _PredLayer(nn.Module):
    def __init__(self, d: int, inner: int):
        super().__init__()
        attn = nn.Module()
        attn.norm = nn.LayerNorm(d)
        attn.to_qkv = nn.Linear(d, 3 * inner, bias=False)
        attn.to_out = nn.Sequential(nn.Linear(inner, d))
        ff = nn.Module()
        ff.net = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, 2 * d), nn.GELU(), nn.Dropout(0.0), nn.Linear(2 * d, d))
        self.add_module("0", attn)
        self.add_module("1", ff)


class SynthWorld(nn.Module):
    """encoder.blocks.{i}.attn.qkv|proj, mlp.fc1|fc2; predictor.transformer.layers.{i}.0/1...; Conv1d
    proprio/action encoders; a conv decoder; a non-persistent mask buffer and a persistent one."""

    def __init__(self, d: int = 13, blocks: int = 12, pred_layers: int = 2, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.encoder = nn.Module()
        self.encoder.patch_embed = nn.Module()
        self.encoder.patch_embed.proj = nn.Conv2d(3, d, 4, 4)
        self.encoder.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.encoder.blocks = nn.ModuleList(_Block(d) for _ in range(blocks))
        self.encoder.norm = nn.LayerNorm(d)
        self.predictor = nn.Module()
        pd = d + 4
        self.predictor.pos_embedding = nn.Parameter(torch.zeros(1, 5, pd))
        self.predictor.transformer = nn.Module()
        self.predictor.transformer.layers = nn.ModuleList(_PredLayer(pd, 16) for _ in range(pred_layers))
        self.predictor.transformer.norm = nn.LayerNorm(pd)
        self.predictor.register_buffer("mask", torch.ones(5, 5), persistent=False)
        self.proprio_encoder = nn.Module()
        self.proprio_encoder.patch_embed = nn.Conv1d(2, 2, 1)
        self.action_encoder = nn.Module()
        self.action_encoder.patch_embed = nn.Conv1d(10, 2, 1)
        self.decoder = nn.Sequential(nn.Conv2d(d, 3, 3, padding=1))
        self.decoder.register_buffer("embed", torch.zeros(d, 7))
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.2)
            # an all-zero row and a zero tensor: the quantizer must give exact zeros
            self.encoder.blocks[0].attn.qkv.weight[1].zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - not needed for quant tests
        return x
