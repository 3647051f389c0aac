"""Calibration data for the calibrated quantizers (GPTQ, AWQ, SmoothQuant, and static or OMSE-clipped
activations), drawn from planning-like inputs.

A recipe (`CalibRecipe`: number of episodes, seed) fixes the data completely, so it is stored in the
variant's method options (`calib_episodes`, `calib_seed`) and is part of the variant's content hash:
two recipes are two variants. For each of `episodes` planning problems drawn with the goal sampler
of the model's own world (`model_task`: its Task's `sample_start_goal` under the default
parameters, the Wall's default layout, say) from `numpy.random.default_rng(seed)`:

- the planner's own action samples: `CALIB_SAMPLES` candidate sequences of `CALIB_HORIZON` model
  actions drawn as the first CEM step draws them (mean 0, std 1 in the normalised action space,
  candidate 0 the mean itself), from a torch.Generator seeded with (seed, episode);
- encoder inputs: the frames of the start, the goal and the states the world's true dynamics reaches
  under the first `CALIB_TRAJ` of those action samples after each model step (the task's frames
  along the planner's proposals), rendered at the model's image size;
- predictor inputs: rollouts of the model from the encoded start under all the action samples.

`LayerStats` accumulates, per Linear layer, what GPTQ and AWQ need from its inputs x (n rows, I
features): H = sum x x^T (float64, I x I), n and sum |x| per feature. The layer's squared output error
on the calibration data for any weight W~ is then exactly tr((W - W~) H (W - W~)^T), without keeping x.

`capture_stats` runs the calibration forward with hooks on the requested layers. It runs with
autograd enabled on a model whose parameters do not require grad: nothing is recorded, but the
model then takes its plain code paths (no fused Linear + GELU, whose fc1 has no forward hook; one
batch, no thread-pool row blocks, so the sums are accumulated in a fixed order and are reproducible).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from mbq.errors import ConfigError

CALIB_SAMPLES = 16
CALIB_HORIZON = 5
CALIB_TRAJ = 4
DEFAULT_CALIB_EPISODES = 8
DEFAULT_CALIB_SEED = 0
MAX_CALIB_EPISODES = 256


@dataclass(frozen=True)
class CalibRecipe:
    """How the calibration data is drawn: `episodes` planning problems from `seed`."""

    episodes: int = DEFAULT_CALIB_EPISODES
    seed: int = DEFAULT_CALIB_SEED

    def __post_init__(self) -> None:
        for k in ("episodes", "seed"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"calib_{k} must be an integer, not {v!r}")
        if not 1 <= self.episodes <= MAX_CALIB_EPISODES:
            raise ConfigError(f"calib_episodes must be in 1..{MAX_CALIB_EPISODES}, not {self.episodes}")
        if self.seed < 0:
            raise ConfigError(f"calib_seed must be >= 0, not {self.seed}")

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> CalibRecipe:
        return cls(int(options["calib_episodes"]), int(options["calib_seed"]))


@dataclass(frozen=True, eq=False)
class CalibData:
    """Planning-like model inputs.

    images: (N, S, S, 3) uint8 frames; proprio: (N, 2) float32 raw states of those frames;
    start_index: (E,) rows of the episodes' starts in images; actions: (E * CALIB_SAMPLES, H, A)
    normalised action samples, episode-major.
    """

    images: torch.Tensor
    proprio: torch.Tensor
    start_index: torch.Tensor
    actions: torch.Tensor


# the methods that draw calibration data for their weights (RTN, HQQ and OMSE's weights need none)
CALIBRATED_METHODS = ("gptq", "awq", "smoothquant", "omniquant")


def with_recipe(resolved: Any, episodes: int | None = None, seed: int | None = None) -> Any:
    """`resolved` (a ResolvedVariant of a calibrated method) with its calibration recipe replaced.

    None keeps that part of the recipe. Another recipe is another variant: its content hash changes,
    and its display name gains `-calib<episodes>-seed<seed>` (the default recipe keeps the plain name,
    so it stays the named variant it was). ConfigError for a method that takes no calibration data.
    """
    import dataclasses  # noqa: PLC0415

    from mbq.quant.activations import needs_calibration  # noqa: PLC0415

    # a variant whose weights take no calibration data but whose activations do (static scales, OMSE's
    # clipping) has its recipe in its activation options
    act_side = resolved.method not in CALIBRATED_METHODS and bool(getattr(resolved, "act_bits", None)) and \
        needs_calibration(resolved.method, resolved.act_options)
    if resolved.method not in CALIBRATED_METHODS and not act_side:
        raise ConfigError(
            f"{resolved.name} uses method {resolved.method}, which needs no calibration data, so --calib-episodes "
            f"and --calib-seed do not apply; they choose the recipe of the calibrated methods "
            f"({', '.join(CALIBRATED_METHODS)}: a _gptq or _awq name, or [method] name = \"gptq\" in a bit map) "
            "and of calibrated activations (a _static or _omse name with activation widths)"
        )
    opts = dict(resolved.act_options if act_side else resolved.options)
    old = CalibRecipe.from_options(opts)
    new = CalibRecipe(old.episodes if episodes is None else int(episodes), old.seed if seed is None else int(seed))
    if new == old:
        return resolved
    opts.update(calib_episodes=new.episodes, calib_seed=new.seed)
    base = resolved.name
    for d in (DEFAULT_CALIB_EPISODES, old.episodes):  # a name made here before: rename from its root
        base = base.split(f"-calib{d}-seed")[0]
    name = base if new == CalibRecipe() else f"{base}-calib{new.episodes}-seed{new.seed}"
    if act_side:
        return dataclasses.replace(resolved, name=name, act_options=opts, content_hash="")
    return dataclasses.replace(resolved, name=name, options=opts, content_hash="")


def model_task(model: nn.Module) -> Any:
    """The world a model was trained on (`model.config.task`, a registered `mbq.env` Task): its
    calibration and sensitivity problems are drawn there."""
    from mbq.env import get_task  # noqa: PLC0415

    name = getattr(getattr(model, "config", None), "task", None)
    if not name:
        raise ConfigError("the model does not name its world (config.task), so no calibration problems can be drawn")
    return get_task(str(name))


def collect(model: nn.Module, recipe: CalibRecipe) -> CalibData:
    """Draw the calibration data of `recipe` for `model` (a WorldModelNet: img_size, frameskip,
    action_dim, denormalize_actions, config.task) in the model's own world (`model_task`), under
    the world's default parameters. Deterministic for (recipe, model's normalisation and world).
    Every tensor is made on the CPU whatever torch's default device is."""
    task = model_task(model)
    params = task.default_params()
    rng = np.random.default_rng(recipe.seed)
    fs = int(model.frameskip)
    a_dim = fs * int(model.action_dim)
    states: list[np.ndarray] = []
    starts: list[int] = []
    acts: list[torch.Tensor] = []
    cpu = torch.device("cpu")
    for e in range(recipe.episodes):
        start, goal = task.sample_start_goal(rng, params)
        g = torch.Generator(device=cpu).manual_seed(recipe.seed * 1_000_003 + e)
        noise = torch.randn((CALIB_SAMPLES - 1, CALIB_HORIZON, a_dim), generator=g, dtype=torch.float32, device=cpu)
        cand = torch.cat([torch.zeros((1, CALIB_HORIZON, a_dim), device=cpu), noise])
        acts.append(cand)
        with torch.no_grad():
            raw = model.denormalize_actions(cand[:CALIB_TRAJ].to(model.action_mean.device)).cpu().double().numpy()
        sim = task.simulate(np.repeat(start[None], CALIB_TRAJ, 0), params)
        visited = []
        for t in range(raw.shape[1]):  # the true world under each of the first CALIB_TRAJ samples
            now = sim.step(raw[:, t])
            if (t + 1) % fs == 0:
                visited.append(np.array(now, dtype=np.float64))
        starts.append(sum(len(s) for s in states))
        states.append(np.concatenate([start[None], goal[None], np.stack(visited, axis=1).reshape(-1, start.shape[0])]))
    allstates = np.concatenate(states)
    images = torch.from_numpy(task.render_batch(allstates, int(model.img_size), params))
    return CalibData(
        images=images,
        proprio=torch.from_numpy(np.asarray(task.proprio(allstates), dtype=np.float32)),
        start_index=torch.tensor(starts, dtype=torch.long, device=cpu),
        actions=torch.cat(acts),
    )


class LayerStats:
    """Input statistics of one Linear layer (see the module docstring)."""

    def __init__(self, in_features: int):
        # kept on the CPU in float64 whatever device the model runs on (the quantizers read them there)
        self.H = torch.zeros((in_features, in_features), dtype=torch.float64, device="cpu")
        self.abs_sum = torch.zeros(in_features, dtype=torch.float64, device="cpu")
        self.n = 0

    def add(self, x: torch.Tensor) -> None:
        """x: (..., I) inputs of the layer (any device)."""
        x = x.detach().reshape(-1, x.shape[-1]).to(device="cpu", dtype=torch.float64)
        self.H += x.T @ x
        self.abs_sum += x.abs().sum(dim=0)
        self.n += x.shape[0]

    @classmethod
    def of(cls, x: torch.Tensor) -> LayerStats:
        """Statistics of the inputs x (n, I) (tests and references)."""
        s = cls(x.shape[-1])
        s.add(x)
        return s

    @property
    def abs_mean(self) -> torch.Tensor:
        """(I,) mean |x| per input feature."""
        return self.abs_sum / max(self.n, 1)

    def output_sq_error(self, w: torch.Tensor, w_hat: torch.Tensor) -> float:
        """sum over calibration rows and outputs of (x W^T - x W~^T)^2 = tr(D H D^T), D = W - W~."""
        d = w.to(device=self.H.device, dtype=torch.float64) - w_hat.to(device=self.H.device, dtype=torch.float64)
        return float(((d @ self.H) * d).sum())


@contextlib.contextmanager
def _plain_paths(model: nn.Module) -> Iterator[None]:
    flags = [(p, p.requires_grad) for p in model.parameters()]
    from mbq.model.rowblocks import single_threaded  # noqa: PLC0415

    try:
        for p, _ in flags:
            p.requires_grad_(False)
        # one thread: these small products stall in torch's OpenMP barriers on a busy machine
        with torch.enable_grad(), single_threaded():
            yield
    finally:
        for p, f in flags:
            p.requires_grad_(f)


def encode_calib(model: nn.Module, data: CalibData) -> Any:
    """The model's Latent of every calibration frame (plain code paths)."""
    with _plain_paths(model):
        return model.encode(data.images, data.proprio)


def rollout_calib(model: nn.Module, data: CalibData, z_all: Any = None) -> Any:
    """Rollouts of the model from the encoded starts under the action samples (plain code paths).

    z_all: the Latent of every calibration frame (from `encode_calib`), computed when None.
    Returns a Latent (E * CALIB_SAMPLES, H + 1 frames)."""
    from mbq.plan.protocol import Latent  # noqa: PLC0415

    z_all = encode_calib(model, data) if z_all is None else z_all
    idx = data.start_index
    z0 = Latent(z_all.visual[idx], z_all.proprio[idx]).expand_batch(CALIB_SAMPLES)
    with _plain_paths(model):
        return model.rollout(z0, data.actions.to(z0.visual.device))


def capture_stats(model: nn.Module, data: CalibData, names: Sequence[str], stage: str,
                  z_all: Any = None) -> dict[str, LayerStats]:
    """LayerStats of the named Linear layers of `model` on the calibration forward of `stage`:
    'encoder' (encode every frame) or 'predictor' (rollouts from the encoded starts; z_all: the
    frames' Latent to start from, e.g. from the already-quantized encoder)."""
    mods = dict(model.named_modules())
    stats = {n: LayerStats(mods[n].in_features) for n in names}
    hooks = [mods[n].register_forward_pre_hook(lambda m, inp, n=n: stats[n].add(inp[0])) for n in names]
    try:
        if stage == "encoder":
            encode_calib(model, data)
        else:
            rollout_calib(model, data, z_all)
    finally:
        for h in hooks:
            h.remove()
    return stats


class _Stop(Exception):
    pass


def block_input(model: nn.Module, data: CalibData, block: nn.Module) -> torch.Tensor:
    """The input of encoder block `block` on `encode` of the calibration frames (the forward stops there)."""
    got: list[torch.Tensor] = []

    def hook(m: nn.Module, inp: tuple) -> None:
        got.append(inp[0].detach())
        raise _Stop

    h = block.register_forward_pre_hook(hook)
    try:
        encode_calib(model, data)
    except _Stop:
        pass
    finally:
        h.remove()
    if not got:
        raise ConfigError("the calibration forward never reached the encoder block")
    return got[0]


def block_stats(block: nn.Module, x: torch.Tensor, names: Sequence[str]) -> tuple[dict[str, LayerStats], torch.Tensor]:
    """LayerStats of the Linear layers `names` (relative to `block`) when `block` runs on x, and
    block(x). Same plain code paths as `capture_stats`."""
    mods = dict(block.named_modules())
    stats = {n: LayerStats(mods[n].in_features) for n in names}
    hooks = [mods[n].register_forward_pre_hook(lambda m, inp, n=n: stats[n].add(inp[0])) for n in names]
    try:
        with _plain_paths(block):
            y = block(x)
    finally:
        for h in hooks:
            h.remove()
    return stats, y.detach()
