"""Self-distillation pretraining of the encoder, DINOv2's recipe at toy scale (pure: torch only).

The student (the encoder being trained) and a teacher (its exponential moving average, EMA) see
different augmented views of the same image (multi-crop: two global crops at img_size and several
local crops at half of it, random resized crops with flips and colour jitter). Two losses, as in
DINOv2:

- **DINO (image level)**: a head (MLP, L2-normalised bottleneck, weight-normalised prototypes) maps
  the CLS token to K prototype scores; the student's distribution on every view is pulled towards
  the teacher's centred and sharpened distribution on each *other* global view (cross-entropy).
- **iBOT (patch level)**: on the global views the student sees a share of its patches replaced by
  `mask_token` and predicts, through its own patch head, the teacher's distribution over patch
  prototypes on the unmasked view, at the masked places.

The teacher receives no gradient; its weights follow the student's with a momentum that rises from
`ema_start` to 1 along a cosine; its temperature warms up from 0.04 to `teacher_temp`; its outputs
are centred by Sinkhorn-Knopp (as in DINOv2: each batch spreads over the prototypes, which keeps the
teacher from collapsing onto one prototype or onto the uniform distribution, and makes a short run
learn from its first steps), and the KoLeo term on the student's CLS tokens (DINOv2's, weight
`koleo_weight`) spreads the batch's features. The teacher's encoder is the one kept (as DINOv2
releases its teacher). Everything random comes from one torch.Generator.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from mbq.errors import ConfigError

Progress = Callable[[str, int, int, dict[str, float]], None]


@dataclass(frozen=True)
class DinoSpec:
    """Hyper-parameters of the self-distillation objective (see the module docstring)."""

    global_scale: tuple[float, float] = (0.35, 1.0)  # area share of a global crop
    local_scale: tuple[float, float] = (0.08, 0.35)
    n_local: int = 4
    prototypes: int = 256
    head_hidden: int = 256
    head_bottleneck: int = 64
    student_temp: float = 0.1
    teacher_temp: float = 0.07
    teacher_temp_warmup: float = 0.3  # share of the steps over which it rises from 0.04
    ema_start: float = 0.992
    mask_prob: float = 0.5  # share of global views that are masked ...
    mask_ratio: tuple[float, float] = (0.1, 0.5)  # ... and the share of their patches
    ibot_weight: float = 1.0
    koleo_weight: float = 0.1
    clip_grad: float = 3.0

    def __post_init__(self) -> None:
        for name in ("global_scale", "local_scale", "mask_ratio"):
            lo, hi = getattr(self, name)
            object.__setattr__(self, name, (float(lo), float(hi)))
            if not 0.0 < lo <= hi <= 1.0:
                raise ConfigError(f"{name} must be 0 < lo <= hi <= 1")
        if self.n_local < 0 or self.prototypes < 2 or self.head_hidden < 1 or self.head_bottleneck < 1:
            raise ConfigError("n_local must be >= 0, prototypes >= 2, head sizes >= 1")
        if not 0.0 < self.ema_start < 1.0:
            raise ConfigError("ema_start must be in (0, 1)")
        if self.student_temp <= 0 or self.teacher_temp <= 0:
            raise ConfigError("temperatures must be positive")

    def to_dict(self) -> dict:
        return asdict(self)


class DinoHead(nn.Module):
    """MLP -> L2-normalised bottleneck -> weight-normalised linear map to the prototypes (DINO's head)."""

    def __init__(self, dim: int, hidden: int, bottleneck: int, k: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, bottleneck)
        )
        self.prototypes = nn.Parameter(torch.empty(k, bottleneck))
        for m in self.mlp:
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
        nn.init.trunc_normal_(self.prototypes, std=0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, dim) -> (N, k) prototype scores (cosines)."""
        return F.linear(F.normalize(self.mlp(x), dim=-1), F.normalize(self.prototypes, dim=-1))


class _Pair(nn.Module):
    """Encoder + image head + patch head: one of student and teacher."""

    def __init__(self, encoder: nn.Module, spec: DinoSpec, head: nn.Module, patch_head: nn.Module):
        super().__init__()
        self.encoder = encoder
        self.head = head
        self.patch_head = patch_head


def random_resized_crops(
    x: torch.Tensor, out: int, scale: tuple[float, float], gen: torch.Generator
) -> torch.Tensor:
    """One random resized crop per image, flipped left-right with probability 1/2.

    x: (B, 3, H, W) float; returns (B, 3, out, out). Crop area share ~ U(scale), aspect ratio
    log-uniform in [3/4, 4/3], position uniform where the crop fits; bilinear resampling.
    """
    B = x.shape[0]
    u = torch.rand(B, 5, generator=gen, device="cpu").to(x.device)
    area = scale[0] + (scale[1] - scale[0]) * u[:, 0]
    ratio = torch.exp(math.log(3 / 4) + (math.log(4 / 3) - math.log(3 / 4)) * u[:, 1])
    w = torch.sqrt(area * ratio).clamp(max=1.0)  # in units of the image side
    h = torch.sqrt(area / ratio).clamp(max=1.0)
    cx = (u[:, 2] * (1 - w) + w / 2) * 2 - 1  # centres in [-1, 1] coordinates
    cy = (u[:, 3] * (1 - h) + h / 2) * 2 - 1
    flip = torch.where(u[:, 4] < 0.5, -1.0, 1.0)
    theta = torch.zeros(B, 2, 3, device=x.device)
    theta[:, 0, 0], theta[:, 0, 2] = w * flip, cx
    theta[:, 1, 1], theta[:, 1, 2] = h, cy
    grid = F.affine_grid(theta.to(x.dtype), [B, 3, out, out], align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def colour_jitter(x: torch.Tensor, gen: torch.Generator, p: float = 0.8, grey: float = 0.2) -> torch.Tensor:
    """Brightness, contrast and saturation in [0.6, 1.4] (with probability p), then grey (probability
    `grey`). x: (B, 3, H, W) in [-1, 1]; returns the same shape, clipped to [-1, 1]."""
    B = x.shape[0]
    u = torch.rand(B, 5, generator=gen, device="cpu").to(device=x.device, dtype=x.dtype)
    on = (u[:, 0] < p).to(x.dtype)[:, None, None, None]
    f = 0.6 + 0.8 * u[:, 1:4]
    y = (x + 1) / 2
    j = y * f[:, 0, None, None, None]
    mean = j.mean(dim=(1, 2, 3), keepdim=True)
    j = (j - mean) * f[:, 1, None, None, None] + mean
    gj = 0.299 * j[:, 0:1] + 0.587 * j[:, 1:2] + 0.114 * j[:, 2:3]
    j = (j - gj) * f[:, 2, None, None, None] + gj
    y = on * j + (1 - on) * y
    gy = 0.299 * y[:, 0:1] + 0.587 * y[:, 1:2] + 0.114 * y[:, 2:3]
    y = torch.where((u[:, 4] < grey)[:, None, None, None], gy.expand_as(y), y)
    return (y.clamp(0, 1) * 2 - 1)


def _masks(B: int, P: int, spec: DinoSpec, gen: torch.Generator) -> torch.Tensor:
    """(B, P) bool: a share mask_prob of the rows masks a U(mask_ratio) share of its patches (>= 1)."""
    u = torch.rand(B, 2, generator=gen, device="cpu")
    ratio = spec.mask_ratio[0] + (spec.mask_ratio[1] - spec.mask_ratio[0]) * u[:, 1]
    k = torch.where(u[:, 0] < spec.mask_prob, (ratio * P).round().clamp(min=1), torch.zeros(B, device="cpu"))
    order = torch.rand(B, P, generator=gen, device="cpu").argsort(dim=1)
    return order < k[:, None]


@torch.no_grad()
def sinkhorn_knopp(scores: torch.Tensor, temp: float, iters: int = 3) -> torch.Tensor:
    """(N, K) teacher scores -> (N, K) assignments whose rows sum to 1 and whose columns share the
    mass evenly (DINOv2's Sinkhorn-Knopp centring of the teacher, in place of the EMA centre)."""
    q = torch.exp((scores - scores.max()) / temp).T  # (K, N)
    q = q / q.sum()
    K, N = q.shape
    for _ in range(iters):
        q = q / q.sum(dim=1, keepdim=True) / K
        q = q / q.sum(dim=0, keepdim=True) / N
    return (q * N).T


def koleo(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """DINOv2's KoLeo regulariser: -mean log distance of each L2-normalised row to its nearest
    other row; pushes the batch's features apart. x: (N, D) with N >= 2."""
    z = F.normalize(x, dim=-1, eps=eps)
    d = torch.cdist(z, z)
    d = d + torch.eye(len(z), dtype=z.dtype, device=z.device) * 1e4
    return -torch.log(d.min(dim=1).values + eps).mean()


def _ema(step: int, total: int, start: float) -> float:
    return 1.0 - (1.0 - start) * (math.cos(math.pi * step / max(1, total)) + 1) / 2


def _teacher_temp(step: int, total: int, spec: DinoSpec) -> float:
    warm = max(1, int(total * spec.teacher_temp_warmup))
    if step >= warm:
        return spec.teacher_temp
    return 0.04 + (spec.teacher_temp - 0.04) * step / warm


class DinoTrainer:
    """State of one self-distillation run; `step(images)` takes one optimiser step.

    images: (B, 3, S, S) float in [-1, 1] (the encoder's input). The student's encoder is the one
    passed in (trained in place); `teacher_encoder` is its EMA copy.
    """

    def __init__(self, encoder: nn.Module, spec: DinoSpec, total_steps: int, gen: torch.Generator,
                 lr: float, weight_decay: float, warmup_frac: float):
        self.spec, self.total, self.gen = spec, total_steps, gen
        self.lr, self.wd, self.warmup_frac = lr, weight_decay, warmup_frac
        dev = next(encoder.parameters()).device
        # the heads are initialised on the CPU (the reproducible draw) and then join the encoder's device
        with torch.random.fork_rng(devices=[]), torch.device("cpu"):
            torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=gen, device="cpu")))
            head, patch_head = (DinoHead(encoder.cfg.dim, spec.head_hidden, spec.head_bottleneck, spec.prototypes)
                                for _ in range(2))
        self.student = _Pair(encoder, spec, head.to(dev), patch_head.to(dev))
        self.teacher = copy.deepcopy(self.student)
        for p in self.teacher.parameters():
            p.requires_grad_(False)
        decay = [p for n, p in self.student.named_parameters() if p.ndim >= 2 and "pos_embed" not in n]
        rest = [p for n, p in self.student.named_parameters() if not (p.ndim >= 2 and "pos_embed" not in n)]
        self.opt = torch.optim.AdamW(
            [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}], lr=lr
        )
        self.n = 0

    @property
    def teacher_encoder(self) -> nn.Module:
        return self.teacher.encoder

    def _lr(self) -> float:
        warm = max(1, int(self.total * self.warmup_frac))
        if self.n < warm:
            return self.lr * (self.n + 1) / warm
        return self.lr * 0.5 * (1.0 + math.cos(math.pi * (self.n - warm) / max(1, self.total - warm)))

    def views(self, images: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The augmented global views (2, at S px) and local views (n_local, at S/2 px)."""
        s = self.spec
        S = images.shape[-1]
        p = self.student.encoder.patch_size
        small = max(p, (S // 2) // p * p)
        glob = [colour_jitter(random_resized_crops(images, S, s.global_scale, self.gen), self.gen) for _ in range(2)]
        loc = [colour_jitter(random_resized_crops(images, small, s.local_scale, self.gen), self.gen)
               for _ in range(s.n_local)]
        return glob, loc

    def losses(self, images: torch.Tensor, train: bool = True) -> dict[str, torch.Tensor]:
        """DINO and iBOT losses on one batch (and, when train, the centres' update inputs)."""
        s = self.spec
        glob, loc = self.views(images)
        B = images.shape[0]
        P = self.student.encoder.cfg.num_patches
        t_temp = _teacher_temp(self.n, self.total, s)
        with torch.no_grad():
            t_tok = self.teacher.encoder.tokens(torch.cat(glob))  # (2B, 1+P, D)
            t_cls = self.teacher.head(t_tok[:, 0])  # (2B, K)
            t_prob = sinkhorn_knopp(t_cls, t_temp).chunk(2)
        masks = torch.cat([_masks(B, P, s, self.gen) for _ in range(2)]).to(images.device)  # (2B, P)
        s_tok = self.student.encoder.tokens(torch.cat(glob), masks)
        s_cls = [self.student.head(s_tok[:, 0])]
        if loc:
            l_tok = self.student.encoder.tokens(torch.cat(loc))
            s_cls.append(self.student.head(l_tok[:, 0]))
        s_logp = F.log_softmax(torch.cat(s_cls) / s.student_temp, dim=-1).chunk(2 + len(loc))
        dino, n_terms = 0.0, 0
        for iq, q in enumerate(t_prob):
            for v, lp in enumerate(s_logp):
                if v == iq:
                    continue
                dino = dino + (-(q * lp).sum(-1)).mean()
                n_terms += 1
        dino = dino / n_terms
        out = {"dino": dino, "t_cls": t_cls}
        if masks.any():
            with torch.no_grad():
                t_patch = self.teacher.patch_head(t_tok[:, 1:][masks])
                t_pp = sinkhorn_knopp(t_patch, t_temp)
            s_patch = self.student.patch_head(s_tok[:, 1:][masks])
            ibot = (-(t_pp * F.log_softmax(s_patch / s.student_temp, dim=-1)).sum(-1)).mean()
            out["ibot"], out["t_patch"] = ibot, t_patch
        else:
            out["ibot"] = torch.zeros((), device=images.device)
        out["koleo"] = sum(koleo(c) for c in s_tok[:, 0].chunk(2)) / 2 if B > 1 else torch.zeros((), device=images.device)
        out["loss"] = out["dino"] + s.ibot_weight * out["ibot"] + s.koleo_weight * out["koleo"]
        with torch.no_grad():
            out["teacher_entropy"] = -(torch.cat(t_prob) * torch.cat(t_prob).clamp_min(1e-12).log()).sum(-1).mean()
        return out

    def step(self, images: torch.Tensor) -> dict[str, float]:
        """One optimiser step on images (B, 3, S, S); returns the losses as floats."""
        s = self.spec
        self.student.train()
        lr = self._lr()
        for g in self.opt.param_groups:
            g["lr"] = lr
        out = self.losses(images)
        self.opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        if s.clip_grad > 0:
            torch.nn.utils.clip_grad_norm_(self.student.parameters(), s.clip_grad)
        self.opt.step()
        m = _ema(self.n, self.total, s.ema_start)
        with torch.no_grad():
            for pt, ps in zip(self.teacher.parameters(), self.student.parameters()):
                pt.mul_(m).add_(ps.detach(), alpha=1 - m)
        self.n += 1
        return {k: float(out[k].detach()) for k in ("loss", "dino", "ibot", "koleo", "teacher_entropy")}


__all__ = ["DinoHead", "DinoSpec", "DinoTrainer", "colour_jitter", "random_resized_crops"]
