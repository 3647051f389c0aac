"""A world model that predicts with the Wall's true dynamics: the planner's ceiling.

`TrueDynamicsModel` implements the planner's WorldModel protocol without learning anything: its
latent is the dot's position (proprio, in canvas pixels) and an empty visual part, and its rollout
executes the denormalised plan in mbq.env's own dynamics. Planned with the same CEM/MPC, budget and
noise as a learned model, it answers "would a perfect model have solved this episode?": under the
last-frame objective its cost is alpha x the squared Euclidean distance to the goal, so what it fails
is the planner's (a plan stuck at the wall, closer to the goal than any path through the door), and
the gap between it and a learned model is the model's.

The action space is borrowed from a reference model (its action normalisation), so CEM's samples
are the same raw actions for both. One fixed layout per instance: `encode` checks every image it is
given against the render of that layout and refuses an episode of another one.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from mbq.errors import InputError
from mbq.plan.protocol import Latent, WorldModel


class TrueDynamicsModel:
    """The Wall's real dynamics behind the WorldModel protocol (see the module docstring)."""

    def __init__(self, reference: WorldModel, layout: Any = None):
        from mbq.env import Layout

        self.reference = reference
        self.layout = Layout.parse(layout)
        self.frameskip = int(reference.frameskip)
        self.action_dim = int(reference.action_dim)
        self.img_size = int(reference.img_size)

    def denormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return self.reference.denormalize_actions(actions)

    def encode(self, images: torch.Tensor, proprio: torch.Tensor) -> Latent:
        from mbq.env import render_batch

        xy = proprio.detach().double().cpu().numpy().reshape(-1, 2)
        expected = render_batch(xy, self.img_size, self.layout.wall_x, self.layout.door_y)
        if not np.array_equal(np.asarray(images.cpu()), expected):
            raise InputError(
                f"an image does not show layout W={self.layout.wall_x}, D={self.layout.door_y} with the dot at its "
                "state; build TrueDynamicsModel with that episode's layout"
            )
        return self._latent(torch.from_numpy(xy)[:, None])

    def rollout(self, z0: Latent, actions: torch.Tensor) -> Latent:
        from mbq.env import rollout_batch

        raw = self.denormalize_actions(actions).double().cpu().numpy()
        start = z0.proprio[:, -1].double().cpu().numpy()
        traj = rollout_batch(start, raw, self.layout.wall_x, self.layout.door_y)[:, :: self.frameskip]
        return self._latent(torch.from_numpy(traj))

    @staticmethod
    def _latent(xy: torch.Tensor) -> Latent:
        """(B, T, 2) positions -> Latent(visual (B, T, 1, 1) zeros, proprio = positions in pixels)."""
        xy = xy.float()
        return Latent(xy.new_zeros(*xy.shape[:2], 1, 1), xy)


__all__ = ["TrueDynamicsModel"]
