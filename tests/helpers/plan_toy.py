"""An analytic world model for planner tests: latent = position, linear dynamics.

encode ignores the image: visual = position / 64 tiled over P patches (P, 2), proprio = position / 64.
A normalised model action a (10 numbers, time-major (x, y) pairs) denormalises to raw = a * std + mean
per entry; the model predicts position += gain * 2 * sum of the frameskip raw actions (the env's
step is p + 2a, walls ignored). With gain = 1 and no wall in the way the model is exact, so the
optimal plan is known in closed form: the summed raw action of the horizon is (goal - start) / 2.
"""

from __future__ import annotations

import torch

from mbq.plan.protocol import Latent


class LinearToyModel:
    frameskip = 5
    action_dim = 2

    def __init__(self, img_size: int = 16, patches: int = 4, gain: float = 1.0, act_mean=(0.0, 0.0), act_std=(1.0, 1.0)):
        self.img_size = img_size
        self.patches = patches
        self.gain = gain
        self.act_mean = torch.tensor(act_mean, dtype=torch.float32)
        self.act_std = torch.tensor(act_std, dtype=torch.float32)
        self.rollout_calls = 0
        self.rollout_rows = 0

    def _latent(self, pos: torch.Tensor) -> Latent:  # pos (B, T, 2)
        z = pos / 64.0
        return Latent(z.unsqueeze(2).expand(-1, -1, self.patches, -1).contiguous(), z.contiguous())

    def encode(self, images: torch.Tensor, proprio: torch.Tensor) -> Latent:
        assert images.dtype == torch.uint8 and images.shape[1:] == (self.img_size, self.img_size, 3)
        return self._latent(proprio.float()[:, None, :])

    def denormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        b, h, a = actions.shape
        raw = actions.reshape(b, h * self.frameskip, self.action_dim)
        return raw * self.act_std.to(actions) + self.act_mean.to(actions)

    def rollout(self, z0: Latent, actions: torch.Tensor) -> Latent:
        self.rollout_calls += 1
        self.rollout_rows += actions.shape[0]
        b, h, _ = actions.shape
        pos0 = z0.proprio[:, -1] * 64.0  # (B, 2)
        raw = self.denormalize_actions(actions).reshape(b, h, self.frameskip, self.action_dim).sum(dim=2)
        steps = torch.cumsum(2.0 * self.gain * raw, dim=1)
        pos = torch.cat([pos0[:, None], pos0[:, None] + steps], dim=1)
        return self._latent(pos)
