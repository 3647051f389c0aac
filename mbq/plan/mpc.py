"""Batched model-predictive control over a world (a `mbq.env.Task`: the Wall, PushT): `plan_episodes`.

All episodes of a call are planned together: each MPC iteration runs one batched call of the budget's
planner (`Budget.planner`: CEM, DINO-WM's gradient planner or MPPI, mbq.plan.planners; all episodes
and all their candidates through the world model at once) and steps the environment for all episodes
through the task's batch simulator (`Task.simulate`: for the Wall `mbq.env.step_batch`; for PushT one
pymunk world per episode, kept from the start across iterations, as the original replays all actions
so far from the start state). The world is reached only through the Task of the episodes' `task` name
(rendering, proprio, stepping, success test, distance); all episodes of a call share one task.
The planner is a pure function: it holds no logger, file or database;
it returns one `EpisodeResult` per episode and, if asked, hands each result to a callback as soon as
the episode is finished (so a caller can commit it).

MPC (reference: dino-wm.md section 3), per iteration:
1. encode the current observation, plan goal_H model actions with a fresh planner call (CEM's and
   MPPI's mean 0, GD's actions per its sample_type);
2. execute ALL of them (goal_H * frameskip env steps in the task's worlds);
3. judge success by the budget's `success_at`: "iteration_end" (the original's rule) on the state
   reached at the end of the iteration; "any_step" at the first env step within 4.5 pixels of the
   goal, from which step on the episode holds still (zero action);
4. a succeeded episode is held still from then on; the others replan from the reached state; stop at
   max_iter iterations (or when every episode succeeded).
The outcome's measurements (final distance, divergence signals) are taken on the state where success
was judged (and held), or on the last state for an episode that never succeeded.

The true environment is consulted inside CEM only when the budget's `oracle_stop` asks for it
(mbq.plan.cem): "batch" stops CEM once every episode of the batch being planned succeeds (the
original's rule; the batch is the `batches` label given to `plan_episodes`, by default the whole call,
and only its episodes still being planned take part), "episode" stops each episode on its own; an
oracle judges a mean plan by the same `success_at` rule as execution.

Deliberate differences from the original, documented here and in the README:
- a succeeded episode is not planned again (the original keeps planning every episode of the batch
  until max_iter and discards the plans of succeeded ones; the outcome is the same, the work is not;
  under oracle_stop = "batch" an episode that succeeded in an earlier iteration therefore no longer
  takes part in the all-of-the-batch test).

Determinism: each episode draws its CEM noise from its own torch.Generator seeded with
`EpisodeSpec.noise_seed` (see `episode_noise_seed`), so its outcome does not depend on the other
episodes of the batch, their order, or the process (under oracle_stop = "batch" it depends on the
other episodes of its `batches` group by design, and on nothing else). The batched model calls rely on the model's row
results not depending on the batch size: CEM rollouts have a large batch (episodes x samples, padded
to at least MIN_BATCH sequences), and the small calls (encoding observations, the open-loop divergence
rollouts) are made in fixed-size blocks of `_BLOCK` rows, padded, because CPU kernels switch to other
code paths (with other rounding) for a handful of rows. tests/test_plan_determinism.py checks
bit-identical results across batch compositions, orders and processes, and benchmarks/bench_planner.py
checks the batched and per-episode outcomes of the real model at the benchmark's thread count.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Hashable, Sequence

import numpy as np
import torch

from mbq.env import SUCCESS_RADIUS, get_task  # SUCCESS_RADIUS: the Wall's, re-exported
from mbq.env.base import BatchSim, Task
from mbq.errors import ConfigError, InputError
from mbq.plan.budgets import Budget
from mbq.plan.cem import MIN_BATCH, cem_plan
from mbq.plan.planners import Planner, get_planner
from mbq.plan.protocol import Latent, WorldModel
from mbq.records import SIGNALS

_BLOCK = MIN_BATCH  # rows per small model call (encode, open-loop divergence rollouts)
_NOISE_SEED_VERSION = "mbq-plan-noise/v1"
_SIGNAL_KEYS = ("div_visual_emb", "div_proprio_emb", "visual_dist", "div_visual_emb_fpenc")
assert set(_SIGNAL_KEYS) == set(SIGNALS), "EpisodeResult.signals must carry exactly mbq.records.SIGNALS"


def episode_noise_seed(goal_set_id: str, seed: int, episode: int, rep: int = 0) -> int:
    """The CEM noise seed of one paired episode: a stable hash of (goal set, seed, episode[, rep]).

    rep > 0 is a planner-noise repetition of the same episode (`mbq plan --noise-reps`); rep 0 hashes
    exactly what it always did, so stored episodes keep their noise seed.

    sha256-based, so identical in every process, platform and Python version (unlike hash()).
    Returns a non-negative int below 2**63 (fits SQLite's INTEGER and torch.Generator.manual_seed).
    """
    if not isinstance(goal_set_id, str):
        raise TypeError("goal_set_id must be a str")
    if int(rep) < 0:
        raise InputError(f"the noise rep must be >= 0, got {rep}")
    payload = f"{_NOISE_SEED_VERSION}|{goal_set_id}|{int(seed)}|{int(episode)}" + (f"|rep{int(rep)}" if rep else "")
    payload = payload.encode()
    return int.from_bytes(hashlib.sha256(payload).digest()[:8], "big") & (2**63 - 1)


@dataclass(frozen=True, eq=False)
class EpisodeSpec:
    """One episode to plan, in any registered world.

    task: the world's registered name (`mbq.env.get_task`); start, goal: the task's states
    ((state_dim,) floats: (x, y) canvas pixels for the Wall, 7 numbers for PushT); params: the task's
    parameters, anything `Task.parse_params` takes (the Wall's Layout; None for the default or for a
    world without any), stored parsed; noise_seed: seeds the episode's own CEM noise generator (use
    `episode_noise_seed`).
    """

    task: str
    start: np.ndarray
    goal: np.ndarray
    params: Any
    noise_seed: int

    @classmethod
    def of_task(cls, task: str, start, goal, noise_seed: int, params=None) -> "EpisodeSpec":
        """An episode of any registered world (params None: the task's default parameters)."""
        return cls(task, start, goal, params, noise_seed)

    @classmethod
    def wall(cls, start, goal, wall_x: int, door_y: int, noise_seed: int) -> "EpisodeSpec":
        """A Wall episode under the layout (wall_x, door_y)."""
        for name, v in (("wall_x", wall_x), ("door_y", door_y)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise InputError(f"episode {name} must be an integer, got {v!r}")
        return cls("wall", start, goal, (int(wall_x), int(door_y)), noise_seed)

    def __post_init__(self) -> None:
        task = get_task(self.task)
        dim = len(task.state_names)
        for name in ("start", "goal"):
            v = np.array(getattr(self, name), dtype=np.float64).reshape(-1)
            if v.shape != (dim,) or not np.all(np.isfinite(v)):
                what = "two finite numbers (x, y)" if dim == 2 else f"{dim} finite numbers {list(task.state_names)}"
                raise InputError(f"episode {name} must be {what}, got {getattr(self, name)!r}")
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        object.__setattr__(self, "params", task.parse_params(self.params))
        v = self.noise_seed
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise InputError(f"episode noise_seed must be an integer, got {v!r}")
        object.__setattr__(self, "noise_seed", int(v))
        if not 0 <= self.noise_seed < 2**64:
            raise InputError(f"noise_seed must be in [0, 2**64), got {self.noise_seed}")
        # Raises InputError for states the world does not allow (outside the arena, inside the wall)
        task.check_states(np.stack([self.start, self.goal]), self.params)

    @property
    def params_json(self) -> dict:
        """The task parameters in the JSON form goal sets store ({} for a world without any)."""
        return get_task(self.task).params_json(self.params)

    @property
    def init_dist(self) -> float:
        return float(get_task(self.task).distance(self.start, self.goal))


@dataclass(frozen=True)
class EpisodeResult:
    """The outcome of one planned episode, with diagnostics; the caller decides what to store.

    success: True if the state was within SUCCESS_RADIUS of the goal where the budget's success_at
        judges it (at an MPC iteration's end, or at any executed env step).
    final_dist: Euclidean distance (pixels) from the final state (where success was judged) to the goal.
    init_dist: start-goal distance (pixels).
    mpc_iters: MPC iterations planned for this episode (it stops at success).
    env_steps: env steps executed until the episode finished (success step, or all of them).
    success_step: the env step (1-based) at which success was judged (an iteration's last step under
        success_at = "iteration_end"); None if it never succeeded.
    wall_time_s: this episode's share of the batched call's wall time: every phase's time is split
        evenly among the episodes it served, so the shares of a batch add up to its wall time.
    forward_passes: predictor forward passes spent on this episode, counted per candidate and
        predicted frame (samples x goal_H per CEM or MPPI step run, goal_H per gradient step, whose
        backward pass is not counted).
    cem_steps: the planner's optimisation steps run in total (the name is CEM's) (smaller than mpc_iters * opt_steps after oracle stops).
    final_state: (x, y) of the final state (its first two numbers: the agent's position on PushT).
    final_state_full: the whole final state (the task's state vector).
    actions: the raw env actions executed, one (ax, ay) per env step (env_steps of them); replayed from
        the start with mbq.env.rollout_batch they end exactly at final_state. None where not kept.
    signals: dict with the keys of mbq.records.SIGNALS (NaN where not measurable):
        div_visual_emb: L2 norm of encoder(real final obs).visual - predicted final latent visual, the
            prediction being the open-loop rollout of all executed actions from the initial observation;
        div_proprio_emb: the same for the proprio embedding;
        visual_dist: mean absolute pixel difference between final and goal image (0..255, model img_size);
        div_visual_emb_fpenc: div_visual_emb with the reference (full-precision) model's encoder on the
            real final observation; NaN without a reference model.
    div_visual_sq, div_proprio_sq: the squared norms behind div_visual_emb / div_proprio_emb (summed
        in float64), so a caller can form the original's batch Frobenius norm (`batch_visual_divergence`).
    """

    success: bool
    final_dist: float
    init_dist: float
    mpc_iters: int
    env_steps: int
    wall_time_s: float
    forward_passes: int
    final_state: tuple[float, float]
    signals: dict[str, float] = field(default_factory=dict)
    div_visual_sq: float = math.nan
    div_proprio_sq: float = math.nan
    success_step: int | None = None
    cem_steps: int = 0
    final_state_full: tuple[float, ...] = ()
    actions: tuple[tuple[float, float], ...] | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict (NaN signals stay NaN floats; json.dumps writes them as NaN)."""
        d = dataclasses.asdict(self)
        d["final_state"] = list(self.final_state)
        d["final_state_full"] = list(self.final_state_full)
        return d


def batch_visual_divergence(results: Sequence[EpisodeResult], proprio: bool = False) -> float:
    """The original's batch definition: ONE Frobenius norm over the whole batch of differences.

    = sqrt(sum over episodes of the squared per-episode norms); it grows with the number of episodes
    (it is not divided by it). proprio=True gives the proprio-embedding version.
    """
    sq = [r.div_proprio_sq if proprio else r.div_visual_sq for r in results]
    return float(math.sqrt(math.fsum(sq))) if sq else math.nan


def _model_device(model: WorldModel) -> torch.device:
    params = getattr(model, "parameters", None)
    if callable(params):
        for p in params():
            return p.device
    return torch.device("cpu")


def _encode_blocked(model: WorldModel, images: np.ndarray, proprio: np.ndarray, device: torch.device) -> Latent:
    """model.encode in fixed-size blocks of _BLOCK rows (the last one padded with copies)."""
    n = images.shape[0]
    vis, pro = [], []
    for lo in range(0, n, _BLOCK):
        im = images[lo : lo + _BLOCK]
        pr = proprio[lo : lo + _BLOCK]
        m = im.shape[0]
        if m < _BLOCK:
            im = np.concatenate([im, np.repeat(im[-1:], _BLOCK - m, axis=0)])
            pr = np.concatenate([pr, np.repeat(pr[-1:], _BLOCK - m, axis=0)])
        z = model.encode(
            torch.from_numpy(np.ascontiguousarray(im)).to(device),
            torch.from_numpy(np.ascontiguousarray(pr, dtype=np.float32)).to(device),
        )
        vis.append(z.visual[:m])
        pro.append(z.proprio[:m])
    return Latent(torch.cat(vis), torch.cat(pro))


def _rollout_blocked(model: WorldModel, z0: Latent, actions: torch.Tensor) -> Latent:
    """model.rollout in fixed-size blocks of _BLOCK sequences; returns only the last frame (T = 1)."""
    n = actions.shape[0]
    vis, pro = [], []
    for lo in range(0, n, _BLOCK):
        zv, zp, a = z0.visual[lo : lo + _BLOCK], z0.proprio[lo : lo + _BLOCK], actions[lo : lo + _BLOCK]
        m = a.shape[0]
        if m < _BLOCK:
            pad = _BLOCK - m
            zv = torch.cat([zv, zv[-1:].expand(pad, *zv.shape[1:])])
            zp = torch.cat([zp, zp[-1:].expand(pad, *zp.shape[1:])])
            a = torch.cat([a, a[-1:].expand(pad, *a.shape[1:])])
        z = model.rollout(Latent(zv.contiguous(), zp.contiguous()), a.contiguous())
        vis.append(z.visual[:m, -1:])
        pro.append(z.proprio[:m, -1:])
    return Latent(torch.cat(vis), torch.cat(pro))


class _ActionMap:
    """The model's action normalisation, read off `denormalize_actions` and checked to be affine.

    Needed to express a held step (raw action 0) in the normalised space for the open-loop
    divergence rollout, exactly as the original masks succeeded episodes with normalize(0).
    """

    def __init__(self, model: WorldModel, device: torch.device, dtype: torch.dtype):
        fs, ad = int(model.frameskip), int(model.action_dim)
        self.fs, self.ad, self.width = fs, ad, fs * ad
        # Probe in float64 where the model allows it, so the map is read without float32 rounding.
        try:
            lo, scale, got, probe = self._probe(model, device, torch.float64)
        except (RuntimeError, TypeError):
            lo, scale, got, probe = self._probe(model, device, dtype)
        want = lo + scale * probe
        if got.shape != want.shape or not torch.allclose(got, want, rtol=1e-4, atol=1e-4) or torch.any(scale == 0):
            raise ConfigError(
                "world model's denormalize_actions must be an invertible per-entry affine map, "
                "time-major within each model action (B, H, frameskip*action_dim) -> (B, H*frameskip, action_dim)"
            )
        # The normalised value of a raw zero action, per entry of one model action.
        self.norm_zero = (-lo / scale).to(dtype=dtype, device=device)

    def _probe(self, model: WorldModel, device: torch.device, dtype: torch.dtype):
        w = self.width
        zero = torch.zeros((1, 1, w), device=device, dtype=dtype)
        lo = model.denormalize_actions(zero).double().reshape(w).cpu()
        scale = model.denormalize_actions(torch.ones_like(zero)).double().reshape(w).cpu() - lo
        probe = torch.linspace(-2.0, 2.0, 3 * w, dtype=torch.float64, device="cpu").reshape(1, 3, w)
        got = model.denormalize_actions(probe.to(device=device, dtype=dtype)).double().cpu().reshape(1, 3, w)
        return lo, scale, got, probe

    def to_raw(self, model: WorldModel, actions: torch.Tensor) -> np.ndarray:
        """(E, H, A) normalised -> (E, H*fs, action_dim) float64 raw env actions."""
        return model.denormalize_actions(actions).double().cpu().numpy()


def plan_episodes(
    model: WorldModel,
    specs: Sequence[EpisodeSpec],
    budget: Budget,
    *,
    reference_model: WorldModel | None = None,
    on_episode_done: Callable[[int, EpisodeResult], None] | None = None,
    batches: Sequence[Hashable] | None = None,
) -> list[EpisodeResult]:
    """Plan every episode in `specs` with batched CEM + MPC under `budget`.

    model: a WorldModel (frameskip must equal budget.frameskip).
    specs: E episodes (start, goal, layout, noise seed); planned together.
    reference_model: optional full-precision model whose encoder measures div_visual_emb_fpenc.
    batches: optional E labels: the oracle batches of budget.oracle_stop = "batch" (episodes with one
        label stop CEM together); None = all of `specs` form one batch. Ignored by the other modes.
    on_episode_done(index, result): called once per episode, as soon as it is finished (index into specs).
    Returns E EpisodeResults in the order of `specs`.
    """
    specs = list(specs)
    if not specs:
        return []
    if budget.frameskip != int(model.frameskip):
        raise ConfigError(f"budget {budget.name!r} has frameskip {budget.frameskip} but the model uses {model.frameskip}")
    if batches is not None and len(batches) != len(specs):
        raise ValueError(f"plan_episodes: {len(specs)} episodes but {len(batches)} batch labels")
    made_for = getattr(getattr(model, "config", None), "task", None)  # a WorldModelNet's world
    if isinstance(made_for, str) and made_for != _task_of(specs).name:
        raise ConfigError(f"the model was made for the {made_for!r} world but the episodes are {_task_of(specs).name!r} episodes")
    groups = np.zeros(len(specs), dtype=np.int64)
    if batches is not None:
        ids: dict = {}
        groups = np.array([ids.setdefault(x, len(ids)) for x in batches], dtype=np.int64)
    # Planning is inference: dropout off. Modules left in training mode are switched to eval for the
    # call and restored afterwards, so the caller's object is unchanged.
    modes = [(m, m.training) for m in (model, reference_model) if isinstance(m, torch.nn.Module)]
    try:
        for m, _ in modes:
            m.eval()
        with torch.inference_mode():
            run = _MPCRun(model, specs, budget, reference_model, on_episode_done, groups)
            run.run()
    finally:
        for m, was_training in modes:
            m.train(was_training)
    return run.results  # type: ignore[return-value]


class _MPCRun:
    """The state of one batched MPC call (arrays over the E episodes)."""

    def __init__(self, model, specs, budget, reference_model, on_episode_done, groups):
        t_start = time.perf_counter()
        self.groups = groups
        self.model, self.budget, self.reference_model, self.callback = model, budget, reference_model, on_episode_done
        self.device = _model_device(model)
        self.e = e = len(specs)
        self.img = int(model.img_size)
        self.task = _task_of(specs)
        self.params = [s.params for s in specs]
        # the executing worlds, kept for the whole call; their states are the starts as applied (PushT
        # adds the original's one substep)
        self.sim = self.task.simulate(np.stack([s.start for s in specs]), self.params)
        self.starts = np.asarray(self.sim.states, dtype=np.float64)
        self.goals = np.stack([s.goal for s in specs])
        self.results: list[EpisodeResult | None] = [None] * e
        self.wall_time = np.zeros(e)
        self.goal_img = self._render(self.goals, np.arange(e))
        self.z_goal = _encode_blocked(model, self.goal_img, self._proprio(self.goals), self.device)
        self.z_init = _encode_blocked(model, self._render(self.starts, np.arange(e)), self._proprio(self.starts), self.device)
        self.dtype = self.z_init.visual.dtype
        self.amap = _ActionMap(model, self.device, self.dtype)
        self.gens = [torch.Generator(device="cpu").manual_seed(s.noise_seed) for s in specs]
        self.state = self.starts.copy()
        self.succeeded = np.asarray(self.task.is_success(self.state, self.goals), dtype=bool)
        self.success_step = np.where(self.succeeded, 0, -1)
        self.env_steps = np.zeros(e, dtype=np.int64)
        self.mpc_iters = np.zeros(e, dtype=np.int64)
        self.cem_steps = np.zeros(e, dtype=np.int64)
        self.raw_executed: list[list[np.ndarray]] = [[] for _ in range(e)]  # per episode, per iteration
        # Executed actions in the normalised space, (E, max_iter * H, A), filled as iterations run:
        # the open-loop divergence rollout replays them from the initial observation.
        self.executed = torch.empty((e, budget.max_iter * budget.goal_H, self.amap.width), dtype=self.dtype, device=self.device)
        self.wall_time += (time.perf_counter() - t_start) / e

    def _render(self, states: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return self.task.render_batch(states, self.img, [self.params[i] for i in rows])

    def _proprio(self, states: np.ndarray) -> np.ndarray:
        """What `model.encode` gets as proprio: the task's proprio, or the whole state for a model that
        declares `encodes_state = True` (the true-dynamics models, which need the block's pose too)."""
        return np.asarray(states) if getattr(self.model, "encodes_state", False) else self.task.proprio(states)

    def _oracle_for(self, rows: np.ndarray):
        every = self._judge_every

        def oracle(plans: torch.Tensor, idx: np.ndarray) -> np.ndarray:
            ep = rows[idx]
            raw = self.amap.to_raw(self.model, plans)
            # a fresh world from the current state, as the original's evaluator replays a plan
            sim = self.task.simulate(self.state[ep], [self.params[i] for i in ep])
            return _execute(self.task, sim, raw, self.goals[ep], every)[0]

        return oracle

    def run(self) -> None:
        b, model = self.budget, self.model
        h, fs, ad = b.goal_H, self.amap.fs, self.amap.ad
        # env steps between two success tests: every step, or once at the iteration's end
        self._judge_every = 1 if b.success_at == "any_step" else h * fs
        planner = _planner_for(b.planner)
        already = np.flatnonzero(self.succeeded)  # started inside the goal radius: nothing to plan
        if already.size:
            self._finish(already)
        for it in range(b.max_iter):
            act = np.flatnonzero(~self.succeeded)
            if act.size == 0:
                break
            t0 = time.perf_counter()
            if it == 0:
                z_cur = Latent(self.z_init.visual[act], self.z_init.proprio[act])
            else:
                obs = self._render(self.state[act], act)
                z_cur = _encode_blocked(model, obs, self._proprio(self.state[act]), self.device)
            out = planner(
                model,
                z_cur,
                Latent(self.z_goal.visual[act], self.z_goal.proprio[act]),
                [self.gens[i] for i in act],
                b,
                action_dim=self.amap.width,
                oracle=None if b.oracle_stop == "none" else self._oracle_for(act),
                groups=self.groups[act] if b.oracle_stop == "batch" else None,
                zero_action=self.amap.norm_zero,
            )
            self.cem_steps[act] += out.steps_run
            raw = self.amap.to_raw(model, out.actions)  # (Ea, H*fs, 2)
            ok, step_at, new_state = _execute(self.task, self.sim, raw, self.goals[act], self._judge_every, rows=act)
            n_exec = np.where(ok, step_at, h * fs)  # env steps really executed this iteration
            for j, i in enumerate(act):
                self.raw_executed[i].append(raw[j, : n_exec[j]])
            # Steps after success executed the zero action: record them as normalize(0).
            held = torch.arange(h * fs, device=self.device)[None, :] >= torch.from_numpy(n_exec).to(self.device)[:, None]
            nz = self.amap.norm_zero.reshape(fs, ad).repeat(h, 1)  # (H*fs, 2)
            norm = torch.where(held[:, :, None], nz[None], out.actions.reshape(act.size, h * fs, ad))
            self.executed[torch.from_numpy(act).to(self.device), it * h : (it + 1) * h] = norm.reshape(act.size, h, -1)
            self.state[act] = new_state
            self.success_step[act[ok]] = self.env_steps[act[ok]] + step_at[ok]
            self.env_steps[act] += n_exec
            self.succeeded[act[ok]] = True
            self.mpc_iters[act] += 1
            self.wall_time[act] += (time.perf_counter() - t0) / act.size
            done = act[ok] if it < b.max_iter - 1 else act
            if done.size:
                self._finish(done)

    def _finish(self, done: np.ndarray) -> None:
        """Measure the divergence signals of the finished episodes (batched) and emit their results."""
        t0 = time.perf_counter()
        model, b = self.model, self.budget
        fin_img = self._render(self.state[done], done)
        z_fin = _encode_blocked(model, fin_img, self._proprio(self.state[done]), self.device)
        n_act = int(self.mpc_iters[done[0]]) * b.goal_H
        if np.any(self.mpc_iters[done] * b.goal_H != n_act):
            raise RuntimeError("episodes finishing together must have executed the same number of actions")
        tdone = torch.from_numpy(done).to(self.device)
        z0 = Latent(self.z_init.visual[tdone], self.z_init.proprio[tdone])
        pred = _rollout_blocked(model, z0, self.executed[tdone, :n_act]) if n_act else z0.frame(-1)
        dv = (z_fin.visual[:, -1] - pred.visual[:, -1]).double().flatten(1)
        dp = (z_fin.proprio[:, -1] - pred.proprio[:, -1]).double().flatten(1)
        sq_v = dv.square().sum(dim=1).cpu().numpy()
        sq_p = dp.square().sum(dim=1).cpu().numpy()
        fpenc = np.full(done.size, np.nan)
        if self.reference_model is not None:
            z_ref = _encode_blocked(self.reference_model, fin_img, self.task.proprio(self.state[done]), _model_device(self.reference_model))
            if z_ref.visual.shape[1:] != z_fin.visual.shape[1:]:
                raise ConfigError("the reference model's latent shape differs from the planning model's")
            d = z_ref.visual[:, -1].to(device=self.device, dtype=pred.visual.dtype) - pred.visual[:, -1]
            fpenc = d.double().flatten(1).norm(dim=1).cpu().numpy()
        vis_dist = np.abs(fin_img.astype(np.float64) - self.goal_img[done]).reshape(done.size, -1).mean(axis=1)
        final_dist = _distance(self.task, self.state[done], self.goals[done])
        self.wall_time[done] += (time.perf_counter() - t0) / done.size
        for j, i in enumerate(done):
            ok = bool(self.success_step[i] >= 0)
            r = EpisodeResult(
                success=ok,
                final_dist=float(final_dist[j]),
                init_dist=float(_distance(self.task, self.starts[i][None], self.goals[i][None])[0]),
                mpc_iters=int(self.mpc_iters[i]),
                env_steps=int(self.env_steps[i]),
                wall_time_s=float(self.wall_time[i]),
                forward_passes=int(self.cem_steps[i]) * b.rollouts_per_step * b.goal_H,
                final_state=(float(self.state[i, 0]), float(self.state[i, 1])),
                final_state_full=tuple(float(v) for v in self.state[i]),
                signals={
                    "div_visual_emb": float(math.sqrt(sq_v[j])),
                    "div_proprio_emb": float(math.sqrt(sq_p[j])),
                    "visual_dist": float(vis_dist[j]),
                    "div_visual_emb_fpenc": float(fpenc[j]),
                },
                div_visual_sq=float(sq_v[j]),
                div_proprio_sq=float(sq_p[j]),
                success_step=int(self.success_step[i]) if ok else None,
                cem_steps=int(self.cem_steps[i]),
                actions=tuple(map(tuple, np.concatenate(self.raw_executed[i]).tolist())) if self.raw_executed[i] else (),
            )
            self.results[i] = r
            if self.callback is not None:
                self.callback(int(i), r)


def _planner_for(name: str) -> Planner:
    """The budget's planner; CEM is looked up in this module at call time (tests observe its calls)."""
    return cem_plan if name == "cem" else get_planner(name)


def _task_of(specs: Sequence[EpisodeSpec]) -> Task:
    names = sorted({s.task for s in specs})
    if len(names) != 1:
        raise InputError(f"one planner call plans one world; got episodes of {', '.join(names)}")
    return get_task(names[0])


def _distance(task: Task, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """The reported distances (the Wall's: np.linalg.norm, as before Tasks, bit for bit)."""
    return np.asarray(task.distance(states, goals), dtype=np.float64)


def _execute(task: Task, sim: BatchSim, raw: np.ndarray, goals: np.ndarray, judge_every: int = 1, rows=None):
    """Execute raw action sequences in the task's worlds, testing success every `judge_every` steps.

    sim: the BatchSim holding the episodes (rows: which of its episodes the N sequences drive; all by
    default); raw: (N, T, action_dim); goals: (N, state_dim). Success (task.is_success) is tested after
    env steps judge_every, 2*judge_every, ... (1 = every step, "any_step"; goal_H*frameskip = at each MPC
    iteration's end) and on no other step: a state that passes the test between two tests does not
    count. From a successful test on, the episode is no longer stepped (it holds the judged state).
    Returns (success (N,) bool, 1-based step of success (N,) int (T where none), final states (N, D)).
    """
    n, t_total = raw.shape[0], raw.shape[1]
    total = len(np.asarray(sim.states))
    rows = np.arange(total) if rows is None else np.asarray(rows)
    s = np.asarray(sim.states, dtype=np.float64)[rows].copy()
    ok = np.zeros(n, dtype=bool)
    step_at = np.full(n, t_total, dtype=np.int64)
    for t in range(t_total):
        live = np.flatnonzero(~ok)
        if live.size == 0:
            break
        full = np.zeros((total, raw.shape[2]))
        full[rows[live]] = raw[live, t]
        mask = np.zeros(total, dtype=bool)
        mask[rows[live]] = True
        s[live] = np.asarray(sim.step(full, mask=mask), dtype=np.float64)[rows[live]]
        if (t + 1) % judge_every:
            continue
        hit = np.asarray(task.is_success(s[live], goals[live]), dtype=bool)
        ok[live[hit]] = True
        step_at[live[hit]] = t + 1
    return ok, step_at, s


def _simulate(
    state: np.ndarray, raw: np.ndarray, goals: np.ndarray, wall_x: np.ndarray, door_y: np.ndarray, judge_every: int = 1
):
    """The Wall's `_execute` from (N, 2) states under per-episode layouts wall_x, door_y (N,)."""
    from mbq.env import Layout

    task = get_task("wall")
    params = [Layout(int(w), int(d)) for w, d in zip(wall_x, door_y)]
    return _execute(task, task.simulate(state, params), raw, goals, judge_every)


def random_policy_episodes(model: WorldModel, specs: Sequence[EpisodeSpec], budget: Budget) -> list[EpisodeResult]:
    """The random-policy floor under `budget`: the same execution, random actions instead of plans.

    Each episode executes max_iter * goal_H model actions drawn from N(0, var_scale^2) in the
    normalised action space (from its own generator seeded with noise_seed), denormalised with the
    model's statistics, with the same success rule (budget.success_at) and holding as `plan_episodes`. No world-model
    forward pass is made (forward_passes = 0, the divergence signals are NaN; visual_dist is measured).
    Returns one EpisodeResult per spec, in order.
    """
    specs = list(specs)
    if not specs:
        return []
    if budget.frameskip != int(model.frameskip):
        raise ConfigError(f"budget {budget.name!r} has frameskip {budget.frameskip} but the model uses {model.frameskip}")
    t0 = time.perf_counter()
    device = _model_device(model)
    width = int(model.frameskip) * int(model.action_dim)
    n_act = budget.max_iter * budget.goal_H
    per_iter = budget.goal_H * int(model.frameskip)
    with torch.inference_mode():
        noise = torch.stack(
            [torch.randn((n_act, width), generator=torch.Generator().manual_seed(s.noise_seed), device="cpu") for s in specs]
        )
        raw = model.denormalize_actions((noise * budget.var_scale).to(device)).double().cpu().numpy()
    task = _task_of(specs)
    params = [s.params for s in specs]
    sim = task.simulate(np.stack([s.start for s in specs]), params)
    goals = np.stack([s.goal for s in specs])
    ok, step_at, final = _execute(task, sim, raw, goals, 1 if budget.success_at == "any_step" else per_iter)
    img = int(model.img_size)
    vis = np.abs(
        task.render_batch(final, img, params).astype(np.float64) - task.render_batch(goals, img, params).astype(np.float64)
    ).reshape(len(specs), -1).mean(axis=1)
    final_dist = _distance(task, final, goals)
    share = (time.perf_counter() - t0) / len(specs)
    nan = math.nan
    return [
        EpisodeResult(
            success=bool(ok[i]),
            final_dist=float(final_dist[i]),
            init_dist=specs[i].init_dist,
            mpc_iters=int(-(-int(step_at[i]) // per_iter)),
            env_steps=int(step_at[i]),
            wall_time_s=share,
            forward_passes=0,
            final_state=(float(final[i, 0]), float(final[i, 1])),
            final_state_full=tuple(float(v) for v in final[i]),
            signals={"div_visual_emb": nan, "div_proprio_emb": nan, "visual_dist": float(vis[i]), "div_visual_emb_fpenc": nan},
            success_step=int(step_at[i]) if ok[i] else None,
        )
        for i in range(len(specs))
    ]
