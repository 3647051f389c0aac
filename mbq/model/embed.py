"""DINO-WM's proprio and action encoders: a kernel-1 Conv1d over time (state-dict name patch_embed)."""

from __future__ import annotations

import torch
from torch import nn


class ProprioceptiveEmbedding(nn.Module):
    """(B, T, in_chans) -> (B, T, emb_dim): the same affine map applied to every time step."""

    def __init__(self, in_chans: int, emb_dim: int):
        super().__init__()
        self.patch_embed = nn.Conv1d(in_chans, emb_dim, kernel_size=1, stride=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # A kernel-1 convolution is a linear map; F.linear avoids two transposes in the planner's loop.
        return torch.nn.functional.linear(x, self.patch_embed.weight[:, :, 0], self.patch_embed.bias)
