"""A generic image corpus for pretraining the encoder (the role of DINOv2's LVD-142M, at toy scale).

DINO-WM freezes a DINOv2 encoder that was pretrained on generic photographs, not on the task. mbq
cannot download images, so it draws a varied corpus here, cheaply and deterministically from one
numpy Generator. Four kinds of picture, in the shares of `CorpusSpec`:

- **wall**: Wall frames at random layouts (door row and wall column drawn as the original's
  randomised layouts do) and random dot positions anywhere on the canvas. Half of them keep the
  task's look (mbq.env's renderer as is); the other half are recoloured (background, wall and dot
  colours at random) and their dot is redrawn with a random size (sigma 0.4 to 3 px at img_size).
  The task's own layout is one of 1,125 possible ones, so the task's frames are a small part;
- **shapes**: one to five filled discs, ellipses, rectangles and line segments in random colours on a
  plain or gradient background;
- **textures**: gratings, square-wave stripes and checkerboards at random frequencies, angles and
  phases, in two random colours;
- **noise**: per-pixel noise (grey or colour) and smooth noise (a coarse random grid upsampled);
- **pusht** (share 0 unless asked for; the PushT model's corpus has them, as issue 16 suggests):
  PushT frames (mbq.env.pusht's renderer) at random states drawn wider than the original's reset
  ranges: the agent anywhere in the arena, the block's origin anywhere 40 px inside the walls, any
  angle. Random states, not trajectories: the corpus holds no frame of the training data.

Crops of all of these come from the multi-crop augmentation (mbq.model.pretrain), not from here.
Everything is numpy; images are uint8 (N, S, S, 3).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from mbq.errors import ConfigError

KINDS = ("wall", "shapes", "textures", "noise", "pusht")


@dataclass(frozen=True)
class CorpusSpec:
    """How many images of each kind (shares are normalised) and the generator's seed."""

    size: int = 40000
    wall: float = 0.4
    shapes: float = 0.25
    textures: float = 0.2
    noise: float = 0.15
    seed: int = 0
    pusht: float = 0.0  # last, and 0 by default, so the Wall's corpora draw exactly what they drew before

    def __post_init__(self) -> None:
        if self.size < len(KINDS):
            raise ConfigError(f"corpus size must be at least {len(KINDS)}")
        shares = [self.wall, self.shapes, self.textures, self.noise, self.pusht]
        if min(shares) < 0 or sum(shares) <= 0:
            raise ConfigError("corpus shares must be >= 0 and not all 0")

    def counts(self) -> dict[str, int]:
        """Images per kind, summing to `size` (the rounding remainder goes to the first kind)."""
        shares = np.array([self.wall, self.shapes, self.textures, self.noise, self.pusht], dtype=np.float64)
        n = np.floor(shares / shares.sum() * self.size).astype(int)
        n[0] += self.size - n.sum()
        return dict(zip(KINDS, (int(v) for v in n)))

    def to_dict(self) -> dict:
        return asdict(self)


def _grid(n: int, s: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates (1, S, S) x and y, in pixels."""
    c = np.arange(s, dtype=np.float32) + 0.5
    return c[None, None, :], c[None, :, None]


def _colours(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(0.0, 255.0, (n, 1, 1, 3)).astype(np.float32)


def wall_frames(rng: np.random.Generator, n: int, s: int) -> np.ndarray:
    """(n, s, s, 3) uint8 Wall frames at random layouts and dot positions (see the module docstring)."""
    from mbq.env.wall import CANVAS, RANDOM_DOOR_Y, RANDOM_WALL_X, render_batch

    w = rng.integers(*RANDOM_WALL_X, n)
    d = rng.integers(*RANDOM_DOOR_Y, n)
    states = rng.uniform(2.0, CANVAS - 3.0, (n, 2))
    img = render_batch(states, s, w, d).astype(np.float32)
    recolour = rng.random(n) < 0.5
    k = int(recolour.sum())
    if k:
        sub = img[recolour]
        open_ = sub[..., 0:1] / 255.0  # 1 off the wall, 0 on it (antialiased)
        x, y = _grid(k, s)
        centre = states[recolour] * (s / CANVAS)
        sigma = rng.uniform(0.4, 3.0, (k, 1, 1)).astype(np.float32)
        r2 = (x - centre[:, 0, None, None]) ** 2 + (y - centre[:, 1, None, None]) ** 2
        dot = (np.exp(-r2 / (2 * sigma * sigma)))[..., None] * open_
        bg, wall, dotc = _colours(rng, k), _colours(rng, k), _colours(rng, k)
        out = bg * open_ + wall * (1.0 - open_)
        img[recolour] = out * (1.0 - dot) + dotc * dot
    return np.rint(img).clip(0, 255).astype(np.uint8)


def shape_frames(rng: np.random.Generator, n: int, s: int) -> np.ndarray:
    """(n, s, s, 3) uint8: 1-5 discs, ellipses, rectangles or line segments on a plain/gradient ground."""
    x, y = _grid(n, s)
    c0, c1 = _colours(rng, n), _colours(rng, n)
    ang = rng.uniform(0, 2 * np.pi, (n, 1, 1)).astype(np.float32)
    ramp = ((x * np.cos(ang) + y * np.sin(ang)) / s * 0.7 + 0.5).clip(0, 1)[..., None]
    plain = (rng.random(n) < 0.5)[:, None, None, None]
    img = np.where(plain, c0, c0 * (1 - ramp) + c1 * ramp)
    k_shapes = rng.integers(1, 6, n)
    for j in range(5):
        on = (k_shapes > j)[:, None, None]
        kind = rng.integers(0, 4, n)[:, None, None]
        cx, cy = (rng.uniform(0, s, (2, n, 1, 1))).astype(np.float32)
        a, b = (rng.uniform(1.0, s / 3, (2, n, 1, 1))).astype(np.float32)
        t = rng.uniform(0, np.pi, (n, 1, 1)).astype(np.float32)
        u = (x - cx) * np.cos(t) + (y - cy) * np.sin(t)
        v = -(x - cx) * np.sin(t) + (y - cy) * np.cos(t)
        # signed distance-like values, negative inside; clipped to a one-pixel soft edge
        disc = np.sqrt(u * u + v * v) - a
        ellipse = (np.sqrt((u / a) ** 2 + (v / b) ** 2) - 1.0) * np.minimum(a, b)
        rect = np.maximum(np.abs(u) - a, np.abs(v) - b)
        line = np.maximum(np.abs(v) - rng.uniform(0.4, 1.5, (n, 1, 1)).astype(np.float32), np.abs(u) - a)
        sd = np.where(kind == 0, disc, np.where(kind == 1, ellipse, np.where(kind == 2, rect, line)))
        alpha = ((0.5 - sd).clip(0, 1) * on)[..., None]
        img = img * (1 - alpha) + _colours(rng, n) * alpha
    return np.rint(img).clip(0, 255).astype(np.uint8)


def texture_frames(rng: np.random.Generator, n: int, s: int) -> np.ndarray:
    """(n, s, s, 3) uint8 gratings, square-wave stripes and checkerboards in two random colours."""
    x, y = _grid(n, s)
    f = rng.uniform(0.04, 0.45, (n, 1, 1)).astype(np.float32)  # cycles per pixel
    t = rng.uniform(0, np.pi, (n, 1, 1)).astype(np.float32)
    ph = rng.uniform(0, 2 * np.pi, (2, n, 1, 1)).astype(np.float32)
    a = np.sin(2 * np.pi * f * (x * np.cos(t) + y * np.sin(t)) + ph[0])
    b = np.sin(2 * np.pi * f * (-x * np.sin(t) + y * np.cos(t)) + ph[1])
    kind = rng.integers(0, 3, n)[:, None, None]
    m = np.where(kind == 0, 0.5 + 0.5 * a, np.where(kind == 1, (a > 0), (a > 0) ^ (b > 0))).astype(np.float32)
    img = _colours(rng, n) * (1 - m[..., None]) + _colours(rng, n) * m[..., None]
    return np.rint(img).clip(0, 255).astype(np.uint8)


def noise_frames(rng: np.random.Generator, n: int, s: int) -> np.ndarray:
    """(n, s, s, 3) uint8 per-pixel noise (grey or colour) or smooth noise (upsampled coarse grids)."""
    import torch
    import torch.nn.functional as F

    grey = rng.random(n) < 0.3
    fine = rng.uniform(0, 255, (n, s, s, 3)).astype(np.float32)
    fine[grey] = fine[grey][..., :1]
    out = fine
    smooth = rng.random(n) < 0.5
    for g in (2, 4, 8):
        pick = smooth & (rng.integers(0, 3, n) == {2: 0, 4: 1, 8: 2}[g])
        k = int(pick.sum())
        if k:
            coarse = torch.from_numpy(rng.uniform(0, 255, (k, 3, g, g)).astype(np.float32))
            up = F.interpolate(coarse, size=(s, s), mode="bicubic", align_corners=False)
            out[pick] = up.permute(0, 2, 3, 1).numpy()
    return np.rint(out).clip(0, 255).astype(np.uint8)


def pusht_frames(rng: np.random.Generator, n: int, s: int) -> np.ndarray:
    """(n, s, s, 3) uint8 PushT frames at random states (see the module docstring)."""
    from mbq.env import pusht

    states = np.zeros((n, pusht.STATE_DIM), dtype=np.float64)
    states[:, 0:2] = rng.uniform(0.0, pusht.WORLD, (n, 2))
    states[:, 2:4] = rng.uniform(pusht.WALL_LO + 40.0, pusht.WALL_HI - 40.0, (n, 2))
    states[:, 4] = rng.uniform(0.0, 2 * np.pi, n)
    return pusht.render_batch(states, s)


_MAKERS = {"wall": wall_frames, "shapes": shape_frames, "textures": texture_frames, "noise": noise_frames,
           "pusht": pusht_frames}


def generic_corpus(spec: CorpusSpec, img_size: int, chunk: int = 4096) -> np.ndarray:
    """The corpus of `spec` at img_size: (spec.size, S, S, 3) uint8, kinds shuffled together.

    Deterministic for spec.seed (one numpy Generator, kinds drawn in a fixed order, in chunks).
    """
    rng = np.random.default_rng([spec.seed, 16])
    parts = []
    for kind, n in spec.counts().items():
        for lo in range(0, n, chunk):
            parts.append(_MAKERS[kind](rng, min(chunk, n - lo), img_size))
    images = np.concatenate(parts)
    return images[rng.permutation(len(images))]


__all__ = ["CorpusSpec", "KINDS", "generic_corpus", "noise_frames", "pusht_frames", "shape_frames", "texture_frames",
           "wall_frames"]
