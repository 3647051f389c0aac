"""A DINOv2-style ViT encoder whose state-dict names are DINOv2's.

A real DINOv2 ViT-S/14 state dict (patch_embed.proj, cls_token, pos_embed 1 x 1370 x 384, mask_token,
blocks.{i}.{norm1, attn.qkv, attn.proj, ls1.gamma, norm2, mlp.fc1, mlp.fc2, ls2.gamma}, norm) loads
into the ``dinowm`` preset's encoder unchanged. Attention uses torch's scaled_dot_product_attention; in
CPU inference the MLP's fc1 + GELU run as one fused call (mbq.model.fused).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mbq.model.config import EncoderConfig
from mbq.model.fused import linear_act


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, in_chans: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(in_chans, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # (B, N, D)


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(linear_act(x, self.fc1, self.act))  # fused on the CPU where allowed


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_dim: int, ls_init: float, eps: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, heads)
        self.ls1 = LayerScale(dim, ls_init)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, mlp_dim)
        self.ls2 = LayerScale(dim, ls_init)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoViT(nn.Module):
    """DINOv2-style ViT. forward(x) returns the patch tokens after the final norm (no CLS token).

    x: (B, 3, H, W) float, already normalised (mbq uses (pixels/255 - 0.5) / 0.5, as DINO-WM).
    Returns (B, P, dim) with P = (H / patch) * (W / patch).
    """

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.patch_size = cfg.patch_size
        grid = cfg.pos_grid or cfg.grid
        self.patch_embed = PatchEmbed(cfg.patch_size, 3, cfg.dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, cfg.dim))
        self.mask_token = nn.Parameter(torch.zeros(1, cfg.dim))
        self.blocks = nn.ModuleList(
            Block(cfg.dim, cfg.heads, cfg.mlp_dim, cfg.layerscale_init, cfg.ln_eps) for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(cfg.dim, eps=cfg.ln_eps)
        self._init_weights()

    def _init_weights(self) -> None:
        if self.pos_embed.is_meta:
            return
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def pos_embedding(self, gh: int, gw: int) -> torch.Tensor:
        """(1, 1 + gh*gw, dim): the stored embedding, bicubically resized to a gh x gw grid if needed."""
        n = self.pos_embed.shape[1] - 1
        side = int(round(n**0.5))
        if side == gh and side == gw:
            return self.pos_embed
        cls_pos, patch_pos = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        dim = patch_pos.shape[-1]
        patch_pos = patch_pos.reshape(1, side, side, dim).permute(0, 3, 1, 2)
        # DINOv2's own rule (scale factor (g + 0.1) / side, not a target size), so imported DINO-WM
        # predictors see the features they were trained on
        scale = ((gh + 0.1) / side, (gw + 0.1) / side)
        patch_pos = F.interpolate(patch_pos.float(), scale_factor=scale, mode="bicubic", antialias=False)
        patch_pos = patch_pos.to(self.pos_embed.dtype).permute(0, 2, 3, 1).reshape(1, gh * gw, dim)
        return torch.cat([cls_pos, patch_pos], dim=1)

    def forward(self, x: torch.Tensor, masks: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B, 3, H, W); masks: optional (B, P) bool, True = replace that patch by mask_token."""
        return self.tokens(x, masks)[:, 1:]

    def tokens(self, x: torch.Tensor, masks: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 1 + P, dim): the CLS token, then the patch tokens, after the final norm (as `forward`)."""
        B, _, H, W = x.shape
        tok = self.patch_embed(x)
        if masks is not None:
            tok = torch.where(masks.unsqueeze(-1), self.mask_token.to(tok.dtype).unsqueeze(0), tok)
        tok = torch.cat([self.cls_token.expand(B, -1, -1), tok], dim=1)
        tok = tok + self.pos_embedding(H // self.patch_size, W // self.patch_size)
        for blk in self.blocks:
            tok = blk(tok)
        return self.norm(tok)
