"""Decoders from patch tokens to pictures (visualisation only; planning never needs them).

- ConvDecoder: a small convolutional decoder for the CPU presets.
- VQVAEDecoder: the shape of DINO-WM's VQ-VAE with quantisation switched off (names quantize_b.*,
  upsample_b.blocks.*, dec.blocks.*), including the unused codebook buffers it keeps in its state dict,
  so a real checkpoint's decoder loads and the ``dinowm`` preset's size accounting is exact.

Both take (B, P, D) patch tokens on a square grid and return (B, 3, H, W) images in [-1, 1] units.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from mbq.model.config import DecoderConfig


def _to_map(z: torch.Tensor) -> torch.Tensor:
    B, P, D = z.shape
    g = int(round(math.sqrt(P)))
    return z.transpose(1, 2).reshape(B, D, g, g)


class ConvDecoder(nn.Module):
    """conv3x3 trunk, then one ConvTranspose(k4, s2) stage per factor 2 up to the patch size."""

    def __init__(self, in_dim: int, patch_size: int, cfg: DecoderConfig):
        super().__init__()
        stages = int(round(math.log2(patch_size)))
        if 2**stages != patch_size:
            raise ValueError("the conv decoder needs a power-of-two patch size")
        ch = cfg.channels
        layers: list[nn.Module] = [nn.Conv2d(in_dim, ch, 3, padding=1), nn.ReLU()]
        for _ in range(stages):
            nxt = max(ch // 2, 8)
            layers += [nn.ConvTranspose2d(ch, nxt, 4, stride=2, padding=1), nn.ReLU()]
            ch = nxt
        layers.append(nn.Conv2d(ch, 3, 3, padding=1))
        self.net = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(_to_map(z))


class ResBlock(nn.Module):
    def __init__(self, in_channel: int, channel: int):
        super().__init__()
        self.conv = nn.Sequential(
            nn.ReLU(), nn.Conv2d(in_channel, channel, 3, padding=1), nn.ReLU(), nn.Conv2d(channel, in_channel, 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x) + x


class _Stage(nn.Module):
    def __init__(self, in_channel: int, out_channel: int, channel: int, n_res: int, res_channel: int):
        super().__init__()
        blocks: list[nn.Module] = [nn.Conv2d(in_channel, channel, 3, padding=1)]
        blocks += [ResBlock(channel, res_channel) for _ in range(n_res)]
        blocks += [
            nn.ReLU(),
            nn.ConvTranspose2d(channel, channel // 2, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.ConvTranspose2d(channel // 2, out_channel, 4, stride=2, padding=1),
        ]
        self.blocks = nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(x)


class _Codebook(nn.Module):
    """The VQ-VAE codebook's buffers, unused with quantisation off but part of the state dict."""

    def __init__(self, dim: int, n_embed: int):
        super().__init__()
        self.register_buffer("embed", torch.randn(dim, n_embed))
        self.register_buffer("cluster_size", torch.zeros(n_embed))
        self.register_buffer("embed_avg", self.embed.clone())


class VQVAEDecoder(nn.Module):
    """DINO-WM's VQ-VAE decoder path: tokens (B, P, D) -> (B, 3, 16*g, 16*g) (224 px for a 14 x 14 grid)."""

    def __init__(self, in_dim: int, cfg: DecoderConfig):
        super().__init__()
        self.quantize_b = _Codebook(in_dim, cfg.n_embed)
        self.upsample_b = _Stage(in_dim, in_dim, cfg.channels, cfg.res_blocks, cfg.res_channels)
        self.dec = _Stage(in_dim, 3, cfg.channels, cfg.res_blocks, cfg.res_channels)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.dec(self.upsample_b(_to_map(z)))


def build_decoder(in_dim: int, patch_size: int, cfg: DecoderConfig) -> nn.Module:
    """The decoder described by cfg."""
    if cfg.kind == "vqvae":
        return VQVAEDecoder(in_dim, cfg)
    return ConvDecoder(in_dim, patch_size, cfg)
