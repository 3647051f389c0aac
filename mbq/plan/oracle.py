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
        from mbq.env import get_task

        xy = proprio.detach().double().cpu().numpy().reshape(-1, 2)
        expected = get_task("wall").render_batch(xy, self.img_size, self.layout)
        if not np.array_equal(np.asarray(images.cpu()), expected):
            raise InputError(
                f"an image does not show layout W={self.layout.wall_x}, D={self.layout.door_y} with the dot at its "
                "state; build TrueDynamicsModel with that episode's layout"
            )
        return self._latent(torch.from_numpy(xy)[:, None])

    def rollout(self, z0: Latent, actions: torch.Tensor) -> Latent:
        from mbq.env import get_task

        task = get_task("wall")
        raw = self.denormalize_actions(actions).double().cpu().numpy()
        start = z0.proprio[:, -1].double().cpu().numpy()
        traj = np.empty((start.shape[0], raw.shape[1] + 1, 2))
        traj[:, 0] = start
        for t in range(raw.shape[1]):  # the world's own step, through its Task
            traj[:, t + 1] = task.step_batch(traj[:, t], raw[:, t], self.layout)
        return self._latent(torch.from_numpy(traj[:, :: self.frameskip]))

    @staticmethod
    def _latent(xy: torch.Tensor) -> Latent:
        """(B, T, 2) positions -> Latent(visual (B, T, 1, 1) zeros, proprio = positions in pixels)."""
        xy = xy.float()
        return Latent(xy.new_zeros(*xy.shape[:2], 1, 1), xy)


class PushTTrueDynamicsModel:
    """PushT's real dynamics behind the WorldModel protocol: the PushT planner's ceiling.

    Latent: visual an empty (B, T, 1, 1) part; proprio the block-and-agent features
    (agent x, agent y, block x, block y, 60 cos angle, 60 sin angle) in pixels, float64, so the
    last-frame cost is alpha x the mean squared error of the four positions and of the block's angle
    as the displacement of a point 60 px (the bar's half length) from its origin; velocities, which
    success ignores, do not enter the cost. `encodes_state = True` asks the planner to pass the whole
    7-number state to `encode` (the proprio of a learned PushT model lacks the block's pose); the exact
    states behind encoded latents are kept in a table keyed by their features, from which `rollout`
    starts its worlds. A rollout builds one fresh world per sequence from its state (the original's
    one applying substep, as its evaluator replays a plan) and executes the denormalised plan.

    Actions: normalised with `action_mean` / `action_std` (env units; default the original's fixed
    statistics, mbq.env.pusht.ORIGINAL_ACTION_*), time-major within each model action of `frameskip`.
    """

    encodes_state = True
    ANGLE_RADIUS = 60.0

    def __init__(self, action_mean: Any = None, action_std: Any = None, frameskip: int = 5, img_size: int = 64):
        from mbq.env import pusht

        self.frameskip, self.action_dim, self.img_size = int(frameskip), 2, int(img_size)
        mean = pusht.ORIGINAL_ACTION_MEAN if action_mean is None else action_mean
        std = pusht.ORIGINAL_ACTION_STD if action_std is None else action_std
        self._mean = torch.tensor(np.asarray(mean, dtype=np.float64))
        self._std = torch.tensor(np.asarray(std, dtype=np.float64))
        if self._mean.shape != (2,) or self._std.shape != (2,) or bool(torch.any(self._std <= 0)):
            raise InputError("PushT action statistics must be two means and two positive standard deviations")
        self._states: dict[bytes, np.ndarray] = {}

    def denormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        b, h, a = actions.shape
        raw = actions.reshape(b, h * self.frameskip, self.action_dim)
        return raw * self._std.to(raw) + self._mean.to(raw)

    def _features(self, states: np.ndarray) -> np.ndarray:
        s = np.asarray(states, dtype=np.float64)
        r = self.ANGLE_RADIUS
        return np.concatenate([s[..., 0:4], r * np.cos(s[..., 4:5]), r * np.sin(s[..., 4:5])], axis=-1)

    def _checked_states(self, images: torch.Tensor, proprio: torch.Tensor) -> np.ndarray:
        """The (B, 7) states the planner passed as proprio; InputError unless each image is their render."""
        from mbq.env import pusht

        states = proprio.detach().double().cpu().numpy().reshape(-1, pusht.STATE_DIM)
        if not np.array_equal(np.asarray(images.cpu()), pusht.render_batch(states, self.img_size)):
            raise InputError("an image does not show the PushT state given with it")
        return states

    def encode(self, images: torch.Tensor, proprio: torch.Tensor) -> Latent:
        states = self._checked_states(images, proprio)
        feats = self._features(states)
        for f, s in zip(feats, states):
            self._states[f.tobytes()] = s.copy()
        return self._latent(torch.from_numpy(feats)[:, None])

    def rollout(self, z0: Latent, actions: torch.Tensor) -> Latent:
        from mbq.env import pusht

        feats = z0.proprio[:, -1].double().cpu().numpy()
        try:
            starts = np.stack([self._states[f.tobytes()] for f in feats])
        except KeyError:
            raise InputError("PushTTrueDynamicsModel.rollout starts only from latents it encoded") from None
        raw = self.denormalize_actions(actions.double()).cpu().numpy()
        traj = pusht.rollout_batch(starts, raw)[:, :: self.frameskip]
        return self._latent(torch.from_numpy(self._features(traj)))

    @staticmethod
    def _latent(feats: torch.Tensor) -> Latent:
        feats = feats.double()
        return Latent(feats.new_zeros(*feats.shape[:2], 1, 1), feats)


class PushTEncodedDynamicsModel(PushTTrueDynamicsModel):
    """PushT's real dynamics seen through a learned model's encoder: the gap's split.

    It rolls a plan out in the real world as `PushTTrueDynamicsModel` does, then renders every
    frame at the model's resolution and encodes it with the model's own encoder and proprio
    encoder, so the planner's cost is the model's latent objective on true futures. Planned beside
    the model and the true-dynamics ceiling, it splits the model's gap: what it loses against the
    ceiling is the encoder's (its latent distance does not lead to success), what the model loses
    against it is the predictor's. The exact states behind encoded latents are kept keyed by their
    visual features' bytes (an encoder is deterministic on one machine), from which `rollout` starts.
    """

    def __init__(self, model: Any):
        norm = model.normalization
        super().__init__(norm.action_mean, norm.action_std, frameskip=model.frameskip, img_size=model.img_size)
        self.model = model

    def _encode_states(self, states: np.ndarray) -> Latent:
        """(B, T, 7) states -> the model's Latent of their renders, (B, T, P, Dv) and (B, T, Dp)."""
        from mbq.env import pusht

        b, t = states.shape[:2]
        flat = states.reshape(b * t, pusht.STATE_DIM)
        images = torch.from_numpy(pusht.render_batch(flat, self.img_size))
        with torch.no_grad():
            z = self.model.encode(images, torch.from_numpy(pusht.proprio(flat)).float())
        return Latent(z.visual.reshape(b, t, *z.visual.shape[2:]), z.proprio.reshape(b, t, -1))

    def encode(self, images: torch.Tensor, proprio: torch.Tensor) -> Latent:
        states = self._checked_states(images, proprio)
        z = self._encode_states(states[:, None])
        for v, s in zip(z.visual[:, -1], states):
            self._states[v.numpy().tobytes()] = s.copy()
        return z

    def rollout(self, z0: Latent, actions: torch.Tensor) -> Latent:
        from mbq.env import pusht

        try:
            starts = np.stack([self._states[v.numpy().tobytes()] for v in z0.visual[:, -1].cpu()])
        except KeyError:
            raise InputError("PushTEncodedDynamicsModel.rollout starts only from latents it encoded") from None
        raw = self.denormalize_actions(actions.double()).cpu().numpy()
        return self._encode_states(pusht.rollout_batch(starts, raw)[:, :: self.frameskip])


__all__ = ["PushTEncodedDynamicsModel", "PushTTrueDynamicsModel", "TrueDynamicsModel"]
