"""The interface between the planner and a world model.

The planner only ever talks to a world model through this Protocol, so full-precision, quantized,
imported and analytic toy models are interchangeable.

Shapes: B = batch (episodes x samples), T = frames, P = patches, Dv = visual feature width,
Dp = proprio embedding width, A = frameskip * raw action dim (10 for Wall).
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

import torch


class Latent(NamedTuple):
    """A sequence of latent frames.

    visual: (B, T, P, Dv) float tensor; proprio: (B, T, Dp) float tensor.
    """

    visual: torch.Tensor
    proprio: torch.Tensor

    def frame(self, t: int) -> "Latent":
        """Frame t (keeps a time axis of length 1)."""
        t = t % self.visual.shape[1]
        return Latent(self.visual[:, t : t + 1], self.proprio[:, t : t + 1])

    def expand_batch(self, n: int) -> "Latent":
        """Repeat every batch element n times (interleaved: b0,b0,...,b1,b1,...)."""
        return Latent(self.visual.repeat_interleave(n, dim=0), self.proprio.repeat_interleave(n, dim=0))


@runtime_checkable
class WorldModel(Protocol):
    """What the planner needs from a world model.

    Attributes:
        frameskip: env steps per model action (5 for Wall).
        action_dim: raw env action dimension (2 for Wall).
        img_size: side of the square images `encode` expects.
    """

    frameskip: int
    action_dim: int
    img_size: int

    def encode(self, images: torch.Tensor, proprio: torch.Tensor) -> Latent:
        """Encode observations.

        images: (B, H, W, 3) uint8 at `img_size`; proprio: (B, 2) raw env state (pixels).
        Returns a Latent with T = 1.
        """

    def rollout(self, z0: Latent, actions: torch.Tensor) -> Latent:
        """Predict forward from z0 (T = 1 or num_hist frames) under normalised model actions.

        actions: (B, H, A) in the normalised action space. Returns a Latent with H + 1 frames
        (z0's last frame first, then one frame per action).
        """

    def denormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, H, A) normalised model actions -> (B, H * frameskip, action_dim) raw env actions."""
