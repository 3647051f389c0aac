"""Training a world model on Wall or PushT trajectories (pure: no CLI, no files except through the arguments).

The world is the preset's ``task``: Wall presets train on mbq.env.data's random walks (`DataSpec`),
PushT presets (pusht-small, pusht-tiny) on mbq.env.pusht_data's random and scripted-pushing
trajectories (`PushTDataSpec`, the data of ``mbq data pusht``), with the 4-number proprio
state[0, 1, 5, 6]. The recipe below is the same for both.

Three phases, as DINO-WM with its frozen DINOv2 encoder:

1. Encoder pretraining, self-supervised. Two objectives (``TrainConfig.enc_objective``):

   ``dino`` (the shipped default's, preset wall-dino): DINOv2's self-distillation (DINO on the CLS
   token over multi-crop views, iBOT on masked patches, Sinkhorn-Knopp centring, KoLeo; see
   mbq.model.pretrain) on a generic corpus of drawn pictures (mbq.model.corpus: Wall frames at random
   layouts, colours and dot sizes, shapes, textures, noise), not on the training trajectories, as
   DINOv2 never saw the task. The EMA teacher's encoder is kept, and the share of its output that
   its blocks make on held-out task frames is recorded (``encoder_block_share``).

   ``masked_pixels`` (the previous default's, preset wall-small), on single Wall frames: **masked patch reconstruction**
   (half of the patches replaced by DINOv2's ``mask_token``; a linear head, discarded afterwards,
   reconstructs the pixels of every patch from its output token; pixels that differ from the mean
   training frame weigh more, since the dot covers a few pixels of a static picture). Why this
   objective: DINOv2 itself
   trains a masked-token objective (iBOT) through the same ``mask_token``, so the parameter is used
   for what it exists for; on Wall frames the only thing that varies is the dot, so reconstructing
   masked patches forces every token to carry where the dot is (not only the token whose patch holds
   it), which gives the planner's visual cost a smooth shape; and it needs no augmentations, no
   teacher and no large batches, so it trains in minutes on 2 cores. Contrastive or self-distillation
   objectives (DINO) need augmentations that the Wall's single-dot frames do not support well (the
   wall-dino recipe meets this with its generic corpus, whose pictures do). Its drawback, measured by
   ``mbq models inspect``: the blocks made about 12 % of the encoder's output (the patch embedding
   the rest), so the encoder was close to a linear patch projection and its bits barely mattered.
2. The encoder is frozen and every frame encoded once (cached). The predictor and the proprio/action
   encoders train with DINO-WM's loss: MSE between predicted and target next-frame tokens over the
   visual and proprio features (action features excluded, targets detached), frameskip model steps,
   AdamW, with a short warm-up and cosine decay (DINO-WM uses a constant rate over 100 epochs; a
   decaying rate gets more out of the few epochs a CPU affords).
   Option (off by default, not DINO-WM's): ``rollout_steps`` k > 1 applies the same loss along a
   k-step open-loop rollout (predicted frames fed back with the next action's embedding).
   Then, for wall-small and wall-dino (``tune_epochs`` > 0; not DINO-WM's either), a short second pass at a lower
   rate applies that loss along ``tune_steps``-step rollouts, starting from the one-step model: the
   planner rolls 5 to 12 steps open loop, and this pass cuts the held-out position error after six
   steps by about a quarter. In a probe on the previous default model (already trained further on
   the near-door walks), 0.6 epoch of it lifted dinowm success on the 50 episodes of seed 1 from
   0.86 to 0.90; benchmarks/planner_ceiling.py compares the result with the true dynamics.
3. At the same time the decoder trains on the detached visual latents (reconstruction MSE).

Trajectories are split into training and validation by trajectory; the normalisation statistics come
from the training split only. At the end the open-loop rollout error on held-out trajectories is
measured: from each held-out start frame, the model rolls out the true actions and is compared with the
encoded real frames at every model step (visual and proprio MSE, and the dot position decoded from the
proprio embedding, in canvas pixels), next to a stand-still baseline.

Deterministic for a seed on a given machine: model initialisation, split, batches and masks all come
from generators seeded here.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable

import torch
import torch.nn.functional as F
from torch import nn

from mbq.errors import ConfigError, InputError
from mbq.model.checkpoint import build_model
from mbq.model.config import ModelConfig, get_preset
from mbq.model.corpus import CorpusSpec, generic_corpus
from mbq.model.pretrain import DinoSpec, DinoTrainer
from mbq.model.world import Normalization, WorldModelNet

# progress(phase, done, total, metrics): phase in {"data", "encoder", "encode", "predictor", "tune", "eval"}.
Progress = Callable[[str, int, int, dict[str, float]], None]


@dataclass(frozen=True)
class DataSpec:
    """How to generate the training data if none is given (mbq.env.data.generate_dataset)."""

    episodes: int = 3000
    length: int = 40  # env steps (actions) per trajectory
    door_share: float = 0.4
    seed: int = 0
    near_door: int = 1500  # extra random walks started near the door (see near_door_trajectories)


@dataclass(frozen=True)
class PushTDataSpec:
    """How to generate PushT training data if none is given (mbq.env.pusht_data.generate_dataset,
    the generator of ``mbq data pusht``)."""

    episodes: int = 400
    length: int = 50  # env steps (actions) per trajectory
    seed: int = 0
    scripted_share: float = 0.7
    burst_share: float = 0.0  # scripted contacts followed by random actions instead of a push

    @property
    def task(self) -> str:
        return "pusht"


ENC_OBJECTIVES = ("masked_pixels", "dino")


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters. Epochs count passes over the training frames (encoder) or over
    the training transitions (predictor: every start offset of every training trajectory)."""

    data: DataSpec | PushTDataSpec = field(default_factory=DataSpec)
    val_frac: float = 0.1
    # "masked_pixels": masked patch reconstruction on the training frames (the previous default);
    # "dino": self-distillation (DINO + iBOT, mbq.model.pretrain) on the generic corpus
    enc_objective: str = "masked_pixels"
    corpus: CorpusSpec = field(default_factory=CorpusSpec)
    dino: DinoSpec = field(default_factory=DinoSpec)
    enc_weight_decay: float = 0.04
    enc_epochs: float = 2.0
    enc_batch: int = 256
    enc_lr: float = 1e-3
    mask_ratio: float = 0.5
    dot_weight: float = 20.0  # extra loss weight of pixels that differ from the mean frame
    rollout_steps: int = 1  # 1 = DINO-WM's one-step loss; k > 1 adds the loss along a k-step rollout
    pred_epochs: float = 8.0
    pred_batch: int = 256
    pred_lr: float = 1e-3
    dec_lr: float = 1e-3
    dec_batch: int = 64
    weight_decay: float = 0.01
    warmup_frac: float = 0.05
    tune_epochs: float = 0.0  # a second predictor pass with the loss along tune_steps-step rollouts (0 = none)
    tune_steps: int = 3
    tune_lr: float = 3e-4
    eval_steps: int = 6  # model steps of the held-out open-loop rollout

    def __post_init__(self) -> None:
        if not 0.0 < self.val_frac < 0.5:
            raise ConfigError("val_frac must be in (0, 0.5)")
        if self.enc_epochs < 0 or self.pred_epochs <= 0 or self.tune_epochs < 0:
            raise ConfigError("epochs must be positive")
        if self.tune_epochs > 0 and self.tune_steps < 2:
            raise ConfigError("tune_steps must be at least 2 (the first pass already trains one step)")
        if not 0.0 < self.mask_ratio < 1.0:
            raise ConfigError("mask_ratio must be in (0, 1)")
        if self.enc_objective not in ENC_OBJECTIVES:
            raise ConfigError(f"enc_objective must be one of {', '.join(ENC_OBJECTIVES)}, not {self.enc_objective!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


TRAIN_PRESETS: dict[str, TrainConfig] = {
    "tiny": TrainConfig(
        data=DataSpec(episodes=48, length=15, door_share=0.3, seed=0, near_door=8),
        val_frac=0.2, enc_epochs=2, enc_batch=64, pred_epochs=4, pred_batch=64, pred_lr=2e-3, eval_steps=2,
        tune_epochs=1, tune_steps=2,
    ),
    "wall-small": TrainConfig(enc_epochs=1.0, pred_epochs=6.0, tune_epochs=0.6),
    # Sized for under 45 minutes on the 2-core machine (one thread): ~490 self-distillation steps of
    # 64 images, then 6 predictor epochs of 128 transitions and 0.6 epoch of the 3-step pass
    # (wall-small's predictor schedule; 1.5 + 0.15 epochs left FP planning success at 0.66 of 0.887).
    "wall-dino": TrainConfig(
        enc_objective="dino", corpus=CorpusSpec(size=32000, seed=0), dino=DinoSpec(ema_start=0.98),
        enc_epochs=1.0, enc_batch=64, enc_lr=2e-3, pred_epochs=6.0, pred_batch=128, dec_batch=32,
        tune_epochs=0.6,
    ),
    "dinowm": TrainConfig(pred_batch=32, enc_epochs=0),
    # PushT (issue 21): wall-dino's recipe on PushT. The corpus adds PushT frames at random states
    # (not trajectories) to the generic pictures; the predictor trains on 8,000 trajectories of 50
    # steps from `mbq data pusht`'s generator (70 % scripted pushing) for 6 epochs, then 1 epoch of
    # the multi-step pass over the planner's horizon (5 model steps): sized for 2 threads on the 2-core
    # machine. (Earlier shipped versions: 3 + 0.3 epochs on 1,000 trajectories; 15 + 1 on 2,000;
    # 10 + 1 epochs of a 3-step pass on 4,000 with one thread, whose train loss was still below its
    # held-out loss; then this recipe at the default predictor rate 1e-3.) The predictor's rate 5e-3
    # was chosen by benchmarks/pusht_recipe_probe.py on 2,000 trajectories and adopted because the
    # full model ranks CEM's candidates better in benchmarks/pusht_queries.py (README), not by any
    # planning outcome. Tried and not adopted: burst_share 0.5 (the same ranking of CEM's candidates
    # and the same 25/50 at `pusht` as at rate 1e-3; README).
    "pusht-small": TrainConfig(
        data=PushTDataSpec(episodes=8000, length=50, seed=0),
        enc_objective="dino",
        corpus=CorpusSpec(size=12800, wall=0.1, shapes=0.25, textures=0.2, noise=0.15, pusht=0.3, seed=0),
        dino=DinoSpec(ema_start=0.98), enc_epochs=1.0, enc_batch=64, enc_lr=2e-3,
        pred_epochs=6.0, pred_batch=128, pred_lr=5e-3, dec_batch=16, tune_epochs=1.0, tune_steps=5,
    ),
    "pusht-tiny": TrainConfig(
        data=PushTDataSpec(episodes=24, length=12, seed=0),
        val_frac=0.2, enc_objective="dino",
        corpus=CorpusSpec(size=256, wall=0.1, shapes=0.25, textures=0.2, noise=0.15, pusht=0.3, seed=0),
        enc_epochs=1, enc_batch=32, enc_lr=2e-3, pred_epochs=4, pred_batch=64, pred_lr=2e-3, eval_steps=2,
        tune_epochs=1, tune_steps=2,
    ),
}


@dataclass
class Trajectories:
    """Trajectories of equal length L (env steps).

    images: (N, L+1, H, W, 3) uint8; proprio: (N, L+1, 2) float32 raw; actions: (N, L, 2) float32 raw.
    """

    images: torch.Tensor
    proprio: torch.Tensor
    actions: torch.Tensor
    content_hash: str = ""

    def __post_init__(self) -> None:
        N, T1 = self.images.shape[:2]
        if self.images.dtype != torch.uint8 or self.images.ndim != 5 or self.images.shape[-1] != 3:
            raise InputError("trajectory images must be (N, L+1, H, W, 3) uint8")
        if self.proprio.shape[:2] != (N, T1) or self.actions.shape[:2] != (N, T1 - 1):
            raise InputError("trajectory images, proprio and actions disagree in length")
        if not self.content_hash:
            h = hashlib.sha256()
            for t in (self.images, self.proprio, self.actions):
                h.update(t.contiguous().numpy().tobytes())
            self.content_hash = h.hexdigest()

    @classmethod
    def from_wall_dataset(cls, ds: Any) -> "Trajectories":
        """From an mbq.env.data.WallDataset (no copy of the images)."""
        return cls(
            torch.from_numpy(ds.visual),
            torch.from_numpy(ds.proprio),
            torch.from_numpy(ds.actions.astype("float32", copy=False)),
            content_hash=ds.content_hash,
        )

    @classmethod
    def from_pusht_dataset(cls, ds: Any) -> "Trajectories":
        """From an mbq.env.pusht_data.PushTDataset: proprio = state[0, 1, 5, 6] (no copy of the images)."""
        return cls(
            torch.from_numpy(ds.visual),
            torch.from_numpy(ds.proprio),
            torch.from_numpy(ds.actions.astype("float32", copy=False)),
            content_hash=ds.content_hash,
        )

    @property
    def length(self) -> int:
        return self.actions.shape[1]

    def concat(self, other: "Trajectories") -> "Trajectories":
        """Both sets of trajectories (equal lengths and image sizes); the hash covers both hashes."""
        h = hashlib.sha256(f"{self.content_hash}+{other.content_hash}".encode()).hexdigest()
        return Trajectories(
            torch.cat([self.images, other.images]), torch.cat([self.proprio, other.proprio]),
            torch.cat([self.actions, other.actions]), content_hash=h,
        )

    def subset(self, idx: torch.Tensor) -> "Trajectories":
        return Trajectories(self.images[idx], self.proprio[idx], self.actions[idx], content_hash="subset")


@dataclass
class TrainResult:
    """The trained model (eval mode, statistics set) and what the training measured."""

    model: WorldModelNet
    metrics: dict[str, Any]
    dataset_hash: str
    seed: int
    wall_time_s: float


def generate_data(
    spec: DataSpec | PushTDataSpec, img_size: int, progress: Progress | None = None, workers: int = 1,
) -> Any:
    """An mbq.env.data.WallDataset generated to a DataSpec (fixed layout W=32, D=30), or an
    mbq.env.pusht_data.PushTDataset to a PushTDataSpec (its frames rendered by `workers` processes;
    the same data for any number)."""
    report = progress or (lambda *a: None)
    if isinstance(spec, PushTDataSpec):
        from mbq.env.pusht_data import generate_dataset as pusht_dataset

        return pusht_dataset(
            episodes=spec.episodes, length=spec.length, seed=spec.seed, img_size=img_size,
            scripted_share=spec.scripted_share, progress=lambda stage, done, total: report("data", done, total, {}),
            workers=workers, burst_share=spec.burst_share,
        )
    from mbq.env.data import generate_dataset

    return generate_dataset(
        episodes=spec.episodes, length=spec.length, seed=spec.seed, img_size=img_size, door_share=spec.door_share,
        progress=lambda stage, done, total: report("data", done, total, {}),
    )


def near_door_trajectories(spec: DataSpec, img_size: int) -> Trajectories:
    """spec.near_door random walks of the original recipe, replayed from starts near the door.

    Random walks from uniform starts rarely meet the wall just above or below the door, so a model
    trained on them alone learns the door's edges loosely and lets plans slip through the wall there.
    These walks (mbq.env.data's recipe, seed spec.seed + 1, no steered door episodes) start within
    12 px of a wall face and 14 px of the door's centre row, mirrored in x where needed so that they
    head towards the wall, and are replayed through mbq.env's own dynamics and renderer.
    """
    import numpy as np

    from mbq.env import DEFAULT_LAYOUT, render_batch, rollout_batch
    from mbq.env.data import generate_dataset

    n, lay = spec.near_door, DEFAULT_LAYOUT
    walks = generate_dataset(episodes=n, length=spec.length, seed=spec.seed + 1, img_size=img_size, door_share=0.0)
    rng = np.random.default_rng([spec.seed, 1])
    left = rng.random(n) < 0.5
    gap = rng.uniform(0.5, 12.0, n)
    x = np.where(left, lay.wall_x_min - gap, lay.wall_x_max + gap)
    y = rng.uniform(lay.door_y - 14.0, lay.door_y + 14.0, n)
    actions = walks.actions.astype(np.float64).copy()
    away = np.sign(actions[..., 0].sum(1)) != np.where(left, 1.0, -1.0)
    actions[away, :, 0] *= -1.0
    states = rollout_batch(np.stack([x, y], axis=-1), actions, lay.wall_x, lay.door_y)
    images = render_batch(states.reshape(-1, 2), img_size, lay.wall_x, lay.door_y)
    return Trajectories(
        torch.from_numpy(images.reshape(n, spec.length + 1, img_size, img_size, 3)),
        torch.from_numpy(states.astype(np.float32)),
        torch.from_numpy(actions.astype(np.float32)),
    )


def training_trajectories(
    spec: DataSpec | PushTDataSpec, img_size: int, base: Any = None, progress: Progress | None = None,
) -> Trajectories:
    """The training set of `spec`: `base` (a WallDataset; generated to spec when None) plus the
    spec.near_door walks of `near_door_trajectories`; for a PushTDataSpec, `base` (a PushTDataset,
    e.g. from ``mbq data pusht``; generated to spec when None) alone."""
    if isinstance(spec, PushTDataSpec):
        from mbq.env.pusht_data import PushTDataset

        ds = base if base is not None else generate_data(spec, img_size, progress)
        if not isinstance(ds, PushTDataset):
            raise InputError("a PushT model trains on PushT data ('mbq data pusht'), not on Wall data")
        return Trajectories.from_pusht_dataset(ds)
    from mbq.env.data import WallDataset

    if base is not None and not isinstance(base, WallDataset):
        raise InputError("a Wall model trains on Wall data ('mbq data wall'), not on PushT data")
    data = Trajectories.from_wall_dataset(base if base is not None else generate_data(spec, img_size, progress))
    return data.concat(near_door_trajectories(spec, img_size)) if spec.near_door else data


def normalization_from(data: Trajectories) -> Normalization:
    """Per-dimension mean/std of actions and proprio over all steps of `data`."""
    a = data.actions.reshape(-1, data.actions.shape[-1]).double()
    p = data.proprio.reshape(-1, data.proprio.shape[-1]).double()
    return Normalization(
        tuple(a.mean(0).tolist()), tuple(a.std(0).clamp_min(1e-6).tolist()),
        tuple(p.mean(0).tolist()), tuple(p.std(0).clamp_min(1e-6).tolist()),
    )


def _lr_at(step: int, total: int, base: float, warmup_frac: float) -> float:
    warm = max(1, int(total * warmup_frac))
    if step < warm:
        return base * (step + 1) / warm
    return base * 0.5 * (1.0 + math.cos(math.pi * (step - warm) / max(1, total - warm)))


class _Curve:
    """Mean training loss in `n` equal slices of the run, for the record and the tests."""

    def __init__(self, total: int, n: int = 10):
        self.total, self.n = total, n
        self.sums, self.counts = [0.0] * n, [0] * n

    def add(self, step: int, loss: float) -> None:
        k = min(self.n - 1, step * self.n // self.total)
        self.sums[k] += loss
        self.counts[k] += 1

    def means(self) -> list[float]:
        return [round(s / c, 6) for s, c in zip(self.sums, self.counts) if c]


def _patchify(x: torch.Tensor, p: int) -> torch.Tensor:
    """(B, 3, H, W) -> (B, P, p*p*3), patches row-major as the ViT's tokens."""
    B, C, H, W = x.shape
    x = x.reshape(B, C, H // p, p, W // p, p).permute(0, 2, 4, 3, 5, 1)
    return x.reshape(B, (H // p) * (W // p), p * p * C)


def _pretrain_encoder(
    model: WorldModelNet, frames: torch.Tensor, val_frames: torch.Tensor, tc: TrainConfig,
    gen: torch.Generator, progress: Progress,
) -> dict[str, float]:
    """Masked patch reconstruction on frames (M, H, W, 3) uint8; returns validation metrics."""
    enc = model.encoder
    p = enc.patch_size
    P = model.config.num_patches
    n_mask = max(1, int(round(P * tc.mask_ratio)))
    dev = enc.pos_embed.device
    with torch.random.fork_rng(devices=[]), torch.device("cpu"):  # drawn on the CPU, then moved
        torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=gen, device="cpu")))
        head = nn.Linear(enc.cfg.dim, p * p * 3)
    head = head.to(dev)
    params = list(enc.parameters()) + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=tc.enc_lr, weight_decay=tc.weight_decay)
    M = frames.shape[0]
    steps_per_epoch = max(1, M // tc.enc_batch)
    total = max(1, int(round(tc.enc_epochs * steps_per_epoch)))

    # The dot is the only thing that varies between Wall frames but covers a few pixels of 32 x 32:
    # pixels are weighted by 1 + dot_weight * |frame - mean frame|, so the loss is not spent on the
    # static walls and background alone (the weights come from the frames, no labels).
    with torch.no_grad():
        sub = frames[torch.randperm(M, generator=gen, device="cpu")[:4096]]
        background = model.preprocess(sub).mean(0, keepdim=True)

    def loss_on(imgs: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
        x = model.preprocess(imgs)
        pred = head(enc(x, masks))
        w = 1.0 + tc.dot_weight * (x - background).abs().mean(1, keepdim=True).expand_as(x)
        err = (pred - _patchify(x, p)).square() * _patchify(w, p)
        return err.mean()

    def random_masks(n: int) -> torch.Tensor:
        order = torch.rand(n, P, generator=gen, device="cpu").argsort(dim=1)
        return (order < n_mask).to(dev)  # a permutation per row: exactly n_mask True, at random places

    enc.train()
    curve = _Curve(total)
    step, perm, pos = 0, torch.randperm(M, generator=gen, device="cpu"), 0
    while step < total:
        if pos + tc.enc_batch > M:
            perm, pos = torch.randperm(M, generator=gen, device="cpu"), 0
        idx = perm[pos : pos + tc.enc_batch]
        pos += tc.enc_batch
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, total, tc.enc_lr, tc.warmup_frac)
        loss = loss_on(frames[idx], random_masks(len(idx)))
        curve.add(step, float(loss.detach()))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        if step % 10 == 0 or step == total:
            progress("encoder", step, total, {"loss": float(loss.detach())})
    enc.eval()
    vgen = torch.Generator(device="cpu").manual_seed(1234)
    with torch.no_grad():
        vm = (torch.rand(len(val_frames), P, generator=vgen, device="cpu").argsort(dim=1) < n_mask).to(dev)
        vloss = float(loss_on(val_frames, vm)) if len(val_frames) else float("nan")
    return {
        "encoder_train_loss": float(loss.detach()), "encoder_val_loss": vloss, "encoder_steps": total,
        "encoder_loss_curve": curve.means(),
    }


def _pretrain_dino(
    model: WorldModelNet, task_frames: torch.Tensor, tc: TrainConfig, gen: torch.Generator, progress: Progress,
) -> dict[str, Any]:
    """Self-distillation (DINO + iBOT) on the generic corpus; the EMA teacher's encoder is kept.

    task_frames (M, H, W, 3) uint8 (held-out frames of the task) only measure the block share at
    the end; the corpus holds no trajectory of the training data.
    """
    from mbq.model.inspect import block_share

    enc = model.encoder
    corpus = torch.from_numpy(generic_corpus(tc.corpus, model.config.img_size))
    n_val = min(512, len(corpus) // 10)
    val, train = corpus[:n_val], corpus[n_val:]
    M = len(train)
    steps_per_epoch = max(1, M // tc.enc_batch)
    total = max(1, int(round(tc.enc_epochs * steps_per_epoch)))
    trainer = DinoTrainer(enc, tc.dino, total, gen, lr=tc.enc_lr, weight_decay=tc.enc_weight_decay,
                          warmup_frac=max(tc.warmup_frac, 0.1))
    curve, ent = _Curve(total), _Curve(total)
    step, perm, pos = 0, torch.randperm(M, generator=gen, device="cpu"), 0
    out: dict[str, float] = {}
    while step < total:
        if pos + tc.enc_batch > M:
            perm, pos = torch.randperm(M, generator=gen, device="cpu"), 0
        idx = perm[pos : pos + tc.enc_batch]
        pos += tc.enc_batch
        out = trainer.step(model.preprocess(train[idx]))
        curve.add(step, out["loss"])
        ent.add(step, out["teacher_entropy"])
        step += 1
        if step % 10 == 0 or step == total:
            progress("encoder", step, total, {"loss": out["loss"], "H": out["teacher_entropy"]})
    # the teacher is the encoder kept, as DINOv2 releases its teacher
    enc.load_state_dict(trainer.teacher_encoder.state_dict())
    enc.eval()
    vgen = torch.Generator(device="cpu").manual_seed(1234)
    saved, trainer.gen = trainer.gen, vgen
    with torch.no_grad():
        v = trainer.losses(model.preprocess(val), train=False) if n_val else {}
    trainer.gen = saved
    share = block_share(enc, model.preprocess(task_frames)) if len(task_frames) else None
    return {
        "encoder_train_loss": out.get("loss", float("nan")),
        "encoder_val_loss": float(v["loss"]) if v else float("nan"),
        "encoder_val_dino": float(v["dino"]) if v else float("nan"),
        "encoder_val_ibot": float(v["ibot"]) if v else float("nan"),
        "encoder_steps": total,
        "encoder_loss_curve": curve.means(),
        "encoder_teacher_entropy_curve": ent.means(),
        "encoder_block_share": None if share is None else round(share.share, 5),
        "encoder_displacement": None if share is None else round(share.displacement, 5),
        "corpus_size": len(corpus),
    }


@torch.no_grad()
def _encode_all(model: WorldModelNet, images: torch.Tensor, progress: Progress, batch: int = 512) -> torch.Tensor:
    """(N, T, H, W, 3) uint8 -> (N, T, P, Dv) frozen-encoder features."""
    N, T = images.shape[:2]
    flat = images.reshape(N * T, *images.shape[2:])
    out = []
    for i in range(0, len(flat), batch):
        out.append(model.encode_visual(flat[i : i + batch]))
        progress("encode", min(i + batch, len(flat)), len(flat), {})
    return torch.cat(out).reshape(N, T, *out[0].shape[1:])


class _Cached:
    """Encoded trajectories in the model's normalised units, ready for predictor batches."""

    def __init__(self, model: WorldModelNet, data: Trajectories, visual: torch.Tensor):
        self.images = data.images  # (N, L+1, H, W, 3) uint8, for the decoder's targets
        self.visual = visual  # (N, L+1, P, Dv)
        dev = model.action_mean.device
        self.proprio = model.normalize_proprio(data.proprio.to(dev).float())  # (N, L+1, 2) normalised
        a = (data.actions.to(dev).float() - model.action_mean) / model.action_std  # (N, L, 2)
        fs = model.frameskip
        N, L, d = a.shape
        # model action starting at env step t: a[t : t + fs] flattened, for every t with t + fs <= L
        self.actions = a.unfold(1, fs, 1).permute(0, 1, 3, 2).reshape(N, L - fs + 1, fs * d)
        self.fs, self.L, self.N = fs, L, N


def _window(model: WorldModelNet, c: _Cached, i: torch.Tensor, t: torch.Tensor, h: int):
    """Source tokens of h frames starting at env step t (spaced frameskip) and their target features."""
    fs = c.fs
    ks = torch.arange(h + 1, device="cpu") * fs
    ti = t[:, None] + ks[None]  # (B, h+1)
    vis = c.visual[i[:, None], ti]  # (B, h+1, P, Dv)
    prop = c.proprio[i[:, None], ti]  # (B, h+1, 2)
    act = c.actions[i[:, None], ti[:, :h]]  # (B, h, A)
    pe = model.proprio_encoder(prop)
    ae = model.action_encoder(act)
    src = model.tokens(vis[:, :h], pe[:, :h], ae)
    tgt = torch.cat([vis[:, 1:], pe[:, 1:, None].expand(-1, -1, vis.shape[2], -1)], dim=-1).detach()
    return src, tgt, vis


def _rollout_loss(model: WorldModelNet, c: _Cached, i: torch.Tensor, t: torch.Tensor, k: int, D_keep: int):
    """DINO-WM's loss summed over a k-step open-loop rollout (num_hist 1): each predicted frame, its
    action features overwritten by the next action's embedding, is the next input, as in `rollout`."""
    ti = t[:, None] + torch.arange(k + 1, device="cpu") * c.fs
    vis = c.visual[i[:, None], ti]  # (B, k+1, P, Dv)
    pe = model.proprio_encoder(c.proprio[i[:, None], ti])
    ae = model.action_encoder(c.actions[i[:, None], ti[:, :k]])
    P = vis.shape[2]
    tgt = torch.cat([vis[:, 1:], pe[:, 1:, None].expand(-1, -1, P, -1)], dim=-1).detach()
    x = model.tokens(vis[:, :1], pe[:, :1], ae[:, :1])[:, 0]
    losses = []
    for j in range(k):
        y = model.predictor(x)
        losses.append(F.mse_loss(y[..., :D_keep], tgt[:, j]))
        if j + 1 < k:
            x = torch.cat([y[..., :D_keep], ae[:, j + 1, None].expand(-1, P, -1)], dim=-1)
    return torch.stack(losses).mean(), vis


def _train_predictor(
    model: WorldModelNet, train: _Cached, val: _Cached, tc: TrainConfig, gen: torch.Generator, progress: Progress,
    phase: str = "predictor",
) -> dict[str, float]:
    h = model.num_hist
    k = tc.rollout_steps
    if k > 1 and h != 1:
        raise ConfigError("rollout_steps > 1 needs num_hist 1")
    span = max(h, k) * train.fs
    if train.L < span:
        raise InputError(f"trajectories of {train.L} steps are too short for num_hist {h} x frameskip {train.fs}")
    starts = train.L - span + 1
    pairs = torch.stack(torch.meshgrid(torch.arange(train.N, device="cpu"), torch.arange(starts, device="cpu"),
                                       indexing="ij"), -1).reshape(-1, 2)
    pred_params = (
        list(model.predictor.parameters())
        + list(model.proprio_encoder.parameters())
        + list(model.action_encoder.parameters())
    )
    opt = torch.optim.AdamW(pred_params, lr=tc.pred_lr, weight_decay=tc.weight_decay)
    dec_opt = None
    if model.decoder is not None:
        dec_opt = torch.optim.AdamW(model.decoder.parameters(), lr=tc.dec_lr, weight_decay=tc.weight_decay)
    D_keep = model.config.visual_dim + model.config.proprio_emb_dim
    steps_per_epoch = max(1, len(pairs) // tc.pred_batch)
    total = max(1, int(round(tc.pred_epochs * steps_per_epoch)))
    model.predictor.train()
    curve = _Curve(total)
    step, perm, pos = 0, torch.randperm(len(pairs), generator=gen, device="cpu"), 0
    loss = dec_loss = torch.tensor(float("nan"), device="cpu")
    while step < total:
        if pos + tc.pred_batch > len(pairs):
            perm, pos = torch.randperm(len(pairs), generator=gen, device="cpu"), 0
        b = pairs[perm[pos : pos + tc.pred_batch]]
        pos += tc.pred_batch
        lr = _lr_at(step, total, tc.pred_lr, tc.warmup_frac)
        for g in opt.param_groups:
            g["lr"] = lr
        if k > 1:
            loss, vis = _rollout_loss(model, train, b[:, 0], b[:, 1], k, D_keep)
        else:
            src, tgt, vis = _window(model, train, b[:, 0], b[:, 1], h)
            loss = F.mse_loss(model.predict(src)[..., :D_keep], tgt)
        curve.add(step, float(loss.detach()))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if dec_opt is not None:
            for g in dec_opt.param_groups:
                g["lr"] = _lr_at(step, total, tc.dec_lr, tc.warmup_frac)
            # A slice of the batch is plenty for a visualisation decoder and keeps it off the critical path.
            nd = min(len(b), tc.dec_batch)
            target_img = model.preprocess(train.images[b[:nd, 0], b[:nd, 1]])
            dec_loss = F.mse_loss(model.decoder(vis[:nd, 0].detach()), target_img)
            dec_opt.zero_grad(set_to_none=True)
            dec_loss.backward()
            dec_opt.step()
        step += 1
        if step % 10 == 0 or step == total:
            progress(phase, step, total, {"loss": float(loss.detach()), "dec": float(dec_loss.detach())})
    model.predictor.eval()
    return {
        "predictor_train_loss": float(loss.detach()),
        "predictor_val_loss": _val_loss(model, val, D_keep),
        "decoder_train_loss": float(dec_loss.detach()),
        "predictor_steps": total,
        "predictor_loss_curve": curve.means(),
    }


@torch.no_grad()
def _val_loss(model: WorldModelNet, val: _Cached, D_keep: int) -> float:
    h = model.num_hist
    starts = val.L - h * val.fs + 1
    if val.N == 0 or starts <= 0:
        return float("nan")
    i = torch.arange(val.N, device="cpu").repeat_interleave(starts)
    t = torch.arange(starts, device="cpu").repeat(val.N)
    total, n = 0.0, 0
    for s in range(0, len(i), 1024):
        src, tgt, _ = _window(model, val, i[s : s + 1024], t[s : s + 1024], h)
        total += float(F.mse_loss(model.predict(src)[..., :D_keep], tgt, reduction="sum"))
        n += tgt.numel()
    return total / n


@torch.no_grad()
def rollout_error(model: WorldModelNet, data: Trajectories, steps: int) -> dict[str, list[float]]:
    """Open-loop rollout error on `data` from each trajectory's first frame under its true actions.

    Returns per model step k = 1..K (K = min(steps, L // frameskip)): visual MSE, proprio-embedding MSE,
    the position error in pixels of the proprio's first two numbers (the Wall's dot, PushT's agent;
    decoded from the proprio embedding by least squares),
    and the stand-still baseline's visual MSE and position error (predicting frame 0 forever).
    """
    fs = model.frameskip
    K = min(steps, data.length // fs)
    if K < 1 or len(data.images) == 0:
        return {}
    dev = model.action_mean.device
    z0 = model.encode(data.images[:, 0], data.proprio[:, 0].float())
    acts = model.normalize_actions(data.actions[:, : K * fs].to(dev).float())
    pred = model.rollout(z0, acts)
    idx = torch.arange(K + 1, device="cpu") * fs
    truth_vis = torch.stack([model.encode_visual(data.images[:, j]) for j in idx.tolist()], dim=1)
    truth_prop = model.encode_proprio(data.proprio[:, idx].float())
    W = model.proprio_encoder.patch_embed.weight[:, :, 0]  # (Dp, 2)
    bias = model.proprio_encoder.patch_embed.bias

    def to_px(emb: torch.Tensor) -> torch.Tensor:
        zn = torch.linalg.lstsq(W, (emb - bias).reshape(-1, W.shape[0]).T).solution.T
        return zn.reshape(*emb.shape[:-1], -1) * model.proprio_std + model.proprio_mean

    real_xy = data.proprio[:, idx, :2].to(dev).float()
    pos_err = (to_px(pred.proprio)[..., :2] - real_xy).norm(dim=-1).mean(0)
    still_err = (real_xy[:, :1] - real_xy).norm(dim=-1).mean(0)
    vis_mse = ((pred.visual - truth_vis) ** 2).mean(dim=(0, 2, 3))
    still_vis = ((truth_vis[:, :1] - truth_vis) ** 2).mean(dim=(0, 2, 3))
    prop_mse = ((pred.proprio - truth_prop) ** 2).mean(dim=(0, 2))
    r = lambda x: [round(float(v), 5) for v in x[1:]]  # noqa: E731
    return {
        "visual_mse": r(vis_mse),
        "proprio_mse": r(prop_mse),
        "pos_err_px": r(pos_err),
        "still_visual_mse": r(still_vis),
        "still_pos_err_px": r(still_err),
    }


def train_world_model(
    preset: str | ModelConfig,
    data: Trajectories,
    *,
    config: TrainConfig | None = None,
    seed: int = 0,
    progress: Progress | None = None,
    device: str | torch.device = "cpu",
) -> TrainResult:
    """Train a world model of `preset` on `data` (see the module docstring for the recipe).

    device: where the model trains (the data stays on the CPU and goes over in batches; every random
    draw is made on the CPU from the seed's generator, so the batches and masks are the same on every
    device; the weights are bit-reproducible on one CPU type, not across devices).
    Returns the trained model (eval mode) with metrics: losses, validation losses, and the held-out
    open-loop rollout error. The caller saves it (mbq.model.save_checkpoint).
    """
    t0 = time.perf_counter()
    cfg = get_preset(preset) if isinstance(preset, str) else preset
    tc = config or TRAIN_PRESETS.get(cfg.name, TrainConfig())
    progress = progress or (lambda *a: None)
    if data.images.shape[2] != cfg.img_size:
        raise InputError(f"the data's images are {data.images.shape[2]} px but the model needs {cfg.img_size} px")
    if data.proprio.shape[-1] != cfg.proprio_dim or data.actions.shape[-1] != cfg.action_dim:
        raise InputError(
            f"the data's proprio and actions have {data.proprio.shape[-1]} and {data.actions.shape[-1]} numbers but "
            f"the model ({cfg.name}, task {cfg.task}) needs {cfg.proprio_dim} and {cfg.action_dim}"
        )
    gen = torch.Generator(device="cpu").manual_seed(seed)
    N = data.images.shape[0]
    n_val = max(1, int(round(N * tc.val_frac)))
    if N - n_val < 1:
        raise InputError(f"{N} trajectories are too few to split into training and validation")
    perm = torch.randperm(N, generator=gen, device="cpu")
    train_d, val_d = data.subset(perm[n_val:]), data.subset(perm[:n_val])
    norm = normalization_from(train_d)
    model = build_model(cfg, seed=seed, norm=norm).to(device)
    metrics: dict[str, Any] = {"n_train": N - n_val, "n_val": n_val, "train_config": tc.to_dict()}
    if tc.enc_epochs > 0:
        frames = train_d.images.reshape(-1, *data.images.shape[2:])
        val_frames = val_d.images[:, :: max(1, data.length // 4)].reshape(-1, *data.images.shape[2:])
        if tc.enc_objective == "dino":
            metrics.update(_pretrain_dino(model, val_frames, tc, gen, progress))
        else:
            metrics.update(_pretrain_encoder(model, frames, val_frames, tc, gen, progress))
    for p in model.encoder.parameters():
        p.requires_grad_(False)
    train_c = _Cached(model, train_d, _encode_all(model, train_d.images, progress))
    val_c = _Cached(model, val_d, _encode_all(model, val_d.images, progress))
    metrics.update(_train_predictor(model, train_c, val_c, tc, gen, progress))
    if tc.tune_epochs > 0:
        tune = replace(tc, pred_epochs=tc.tune_epochs, pred_lr=tc.tune_lr, rollout_steps=tc.tune_steps, warmup_frac=0.02)
        metrics.update({f"tune_{k}": v for k, v in _train_predictor(model, train_c, val_c, tune, gen, progress, "tune").items()})
    for p in model.parameters():
        p.requires_grad_(True)
    model.eval()
    metrics["rollout"] = rollout_error(model, val_d, tc.eval_steps)
    progress("eval", 1, 1, {})
    wall = time.perf_counter() - t0
    metrics["wall_time_s"] = round(wall, 1)
    return TrainResult(model=model, metrics=metrics, dataset_hash=data.content_hash, seed=seed, wall_time_s=wall)


__all__ = [
    "DataSpec",
    "Progress",
    "PushTDataSpec",
    "TRAIN_PRESETS",
    "TrainConfig",
    "TrainResult",
    "Trajectories",
    "generate_data",
    "near_door_trajectories",
    "training_trajectories",
    "normalization_from",
    "rollout_error",
    "train_world_model",
]
