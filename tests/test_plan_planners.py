"""The planners beside CEM: budgets naming them, DINO-WM's gradient planner (its update rule on a world
whose gradient is known, and against a port of `GDPlanner.plan`), MPPI, oracle modes and determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mbq.errors import ConfigError
from mbq.plan import Budget, EpisodeSpec, Latent, episode_noise_seed, get_budget, plan_episodes
from mbq.plan.budgets import PLANNER_BUDGETS
from mbq.plan.gd import gd_plan, gd_step
from mbq.plan.mppi import mppi_plan, mppi_update
from mbq.plan.planners import get_planner


# ---- budgets ------------------------------------------------------------------------------------

def test_cem_budgets_keep_their_settings_and_the_planner_key_enters_the_hash():
    b = get_budget("bA")
    assert "planner" not in b.settings() and "lr" not in b.to_dict()  # stored settings as before planners
    assert Budget.from_dict("x", b.settings()).content_hash == b.content_hash
    kw = dict(goal_H=9, opt_steps=2, max_iter=2, success_at="iteration_end", oracle_stop="batch")
    mppi = Budget("m", **kw, planner="mppi")
    assert mppi.content_hash != b.content_hash and mppi.settings()["planner"] == "mppi"
    assert Budget("m", **kw, planner="mppi", mppi_temperature=0.25).content_hash != mppi.content_hash
    gd = Budget("g", **kw, planner="gd")
    assert gd.content_hash not in {b.content_hash, mppi.content_hash}
    assert Budget("g", **kw, planner="gd", lr=0.5).content_hash != gd.content_hash
    assert Budget(**gd.to_dict()) == gd  # the workers' round trip
    assert Budget.from_dict("g", {k: v for k, v in gd.to_dict().items() if k != "name"}) == gd


@pytest.mark.parametrize("kw, msg", [
    (dict(planner="sgd"), "planner must be one of cem, gd, mppi"),
    (dict(lr=0.5), "lr is not read by the cem planner"),
    (dict(planner="gd", samples=64, topk=4), "samples, topk are not read by the gd planner"),
    (dict(planner="mppi", eval_every=3), "eval_every is not read by the mppi planner"),
    (dict(planner="gd", sample_type="uniform"), "sample_type must be one of randn, zero"),
    (dict(planner="gd", lr=0), "lr must be > 0"),
    (dict(planner="gd", eval_every=0), "eval_every must be in"),
    (dict(planner="mppi", momentum=1.0), "momentum must be in [0, 1)"),
    (dict(planner="mppi", min_std=3.0), "min_std <= max_std"),
])
def test_bad_planner_settings_are_one_clear_error(kw, msg):
    with pytest.raises(ConfigError, match=msg.replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")):
        Budget("x", goal_H=2, opt_steps=1, max_iter=1, **kw)


def test_shipped_planner_budgets():
    gd = get_budget("gd_dinowm")
    # conf/planner/mpc_gd.yaml on the Wall's horizon
    assert (gd.planner, gd.goal_H, gd.opt_steps, gd.lr, gd.action_noise, gd.sample_type, gd.eval_every) == (
        "gd", 5, 1000, 1.0, 0.003, "randn", 10)
    assert get_budget("mppi_bA").rollouts_per_step * get_budget("mppi_bA").opt_steps == 300 * 2
    assert {b.planner for b in PLANNER_BUDGETS.values()} == {"gd", "mppi"}
    assert all(b.rules == "iteration_end/batch" for b in PLANNER_BUDGETS.values())
    with pytest.raises(ConfigError, match="redefines the built-in"):
        get_budget("gd_bA", extra={"gd_bA": Budget("gd_bA", goal_H=1, opt_steps=1, max_iter=1)})


# ---- the gradient planner on a world whose gradient is known ----------------------------------

S = 10.0  # the point-mass room's side


class PointMassModel:
    """The point-mass test world as a differentiable world model: latent = position / S (visual: P
    patches of it), position += 0.5 * each raw action (the world's step, unclipped), raw = a * std + mean.

    cost = (1 + alpha) / 2 * |p_T - g|^2 / S^2, so d cost / d a[t, (f, j)] = (1 + alpha) / S^2 * (p_T - g)_j * 0.5 * std_j.
    """

    frameskip, action_dim, img_size, patches = 5, 2, 16, 3
    encodes_state = False

    def __init__(self, std=(1.0, 2.0), mean=(0.1, -0.2)):
        self.std = torch.tensor(std, dtype=torch.float32, device="cpu")
        self.mean = torch.tensor(mean, dtype=torch.float32, device="cpu")

    def _latent(self, pos):  # (B, T, 2)
        z = pos / S
        return Latent(z.unsqueeze(2).expand(-1, -1, self.patches, -1), z)

    def encode(self, images, proprio):
        return self._latent(proprio.float()[:, None, :])

    def denormalize_actions(self, actions):
        b, h, _ = actions.shape
        return actions.reshape(b, h * self.frameskip, 2) * self.std.to(actions) + self.mean.to(actions)

    def rollout(self, z0, actions):
        b, h, _ = actions.shape
        raw = self.denormalize_actions(actions).reshape(b, h, self.frameskip, 2).sum(dim=2)
        p0 = z0.proprio[:, -1] * S
        return self._latent(torch.cat([p0[:, None], p0[:, None] + torch.cumsum(0.5 * raw, dim=1)], dim=1))

    def analytic_grad(self, p0, goal, actions, alpha):
        """(E, H, A) gradient of the cost, from the closed form in the class docstring."""
        pt = p0 + 0.5 * self.denormalize_actions(actions).sum(dim=1)  # (E, 2)
        g = (1 + alpha) / S**2 * (pt - goal) * 0.5 * self.std  # (E, 2)
        return g[:, None, None, :].expand(-1, actions.shape[1], self.frameskip, -1).reshape(actions.shape)


def _pm_latents(model, p0, goal):
    return model.encode(None, p0), model.encode(None, goal)


def test_gd_step_moves_the_actions_downhill_by_dinowm_rule():
    model = PointMassModel()
    p0 = torch.tensor([[2.0, 3.0], [7.0, 1.0], [5.0, 5.0]])
    goal = torch.tensor([[4.0, 4.0], [3.0, 6.0], [5.0, 5.5]])
    z0, zg = _pm_latents(model, p0, goal)
    b = Budget("g", goal_H=2, opt_steps=1, max_iter=1, planner="gd", lr=3.0, alpha=0.5)
    a = torch.randn((3, 2, 10), generator=torch.Generator().manual_seed(1))
    noise = torch.randn((3, 2, 10), generator=torch.Generator().manual_seed(2))
    want_grad = model.analytic_grad(p0, goal, a, b.alpha)
    assert want_grad.abs().min() > 0
    new, cost = gd_step(model, z0, zg, a, noise, b)
    torch.testing.assert_close(new, a - b.lr * want_grad + b.action_noise * noise, rtol=1e-5, atol=1e-6)
    # without noise every episode's cost falls
    quiet, _ = gd_step(model, z0, zg, a, torch.zeros_like(a), b)
    _, after = gd_step(model, z0, zg, quiet, torch.zeros_like(a), b)
    assert torch.all(after < cost)


@pytest.fixture()
def pointmass():
    from mbq.env import base

    base.register_task("pointmass", "helpers.pointmass_task:PointMassTask")
    yield base.get_task("pointmass")
    base._REGISTRY.pop("pointmass", None)
    base._INSTANCES.pop("pointmass", None)


def test_gd_plans_the_point_mass_to_its_goals_inside_mpc(pointmass):
    rng = np.random.default_rng(4)
    specs = []
    for e in range(4):
        start, goal = pointmass.sample_start_goal(rng)
        specs.append(EpisodeSpec.of_task("pointmass", start, goal, episode_noise_seed("pm", 1, e)))
    # with std 0.3 and 4 x 5 raw steps a step of lr 200 removes 45 % of the miss (PointMassModel's
    # gradient); the raw actions needed stay below the world's clip at 1, so the model is exact
    b = Budget("g", goal_H=4, opt_steps=8, max_iter=3, planner="gd", lr=200.0, action_noise=0.0, sample_type="zero")
    res = plan_episodes(PointMassModel(std=(0.3, 0.3), mean=(0.0, 0.0)), specs, b)
    assert all(r.success for r in res), [r.final_dist for r in res]
    assert all(r.forward_passes == r.cem_steps * b.goal_H for r in res)
    # the random-start variant plans too, and its noise comes from the episodes' seeds
    b2 = Budget("g2", goal_H=4, opt_steps=8, max_iter=3, planner="gd", lr=200.0)
    r2 = plan_episodes(PointMassModel(std=(0.3, 0.3), mean=(0.0, 0.0)), specs, b2)
    assert [r.final_state for r in r2] != [r.final_state for r in res]


# ---- against a port of DINO-WM's GDPlanner.plan ------------------------------------------------

def _dinowm_objective(z_pred, z_goal, alpha):
    """objectives.py's mode 'last': the last frame's MSE over everything but the batch axis."""
    v = ((z_pred.visual[:, -1:] - z_goal.visual) ** 2).mean(dim=tuple(range(1, z_pred.visual.ndim)))
    p = ((z_pred.proprio[:, -1:] - z_goal.proprio) ** 2).mean(dim=tuple(range(1, z_pred.proprio.ndim)))
    return v + alpha * p


def _port_of_gdplanner_plan(model, z0, z_goal, init, noises, b):
    """GDPlanner.plan's loop as published (SGD optimizer for its lr and zero_grad, loss.mean() * n_evals,
    a hand-made update with Gaussian noise), with its noise handed in instead of torch.randn_like."""
    actions = init.clone()
    actions.requires_grad = True
    optimizer = torch.optim.SGD([actions], lr=b.lr)
    n_evals = actions.shape[0]
    for i in range(b.opt_steps):
        optimizer.zero_grad()
        loss = _dinowm_objective(model.rollout(z0, actions), z_goal, b.alpha)
        total_loss = loss.mean() * n_evals
        total_loss.backward()
        with torch.no_grad():
            actions_new = actions - optimizer.param_groups[0]["lr"] * actions.grad
            actions_new += noises[i] * b.action_noise
            actions.copy_(actions_new)
    return actions.detach()


def test_gd_plan_reproduces_a_port_of_dinowm_gdplanner_on_a_tiny_model():
    from mbq.model import build_model

    model = build_model("tiny", seed=3).eval()
    e, h = 32, 2  # a full MIN_BATCH: gd_plan pads nothing, so the two make the same model calls
    a_dim = model.frameskip * model.action_dim
    g = torch.Generator().manual_seed(5)
    img = torch.randint(0, 256, (e, model.img_size, model.img_size, 3), dtype=torch.uint8, generator=g)
    pro = torch.rand((e, 2), generator=g) * 40 + 10
    with torch.no_grad():
        z0 = model.encode(img, pro)
        zg = model.encode(img.roll(1, 0), pro.roll(1, 0))
    b = Budget("g", goal_H=h, opt_steps=4, max_iter=1, planner="gd", lr=0.05, action_noise=0.01)
    seeds = list(range(100, 100 + e))
    got = gd_plan(model, z0, zg, [torch.Generator().manual_seed(s) for s in seeds], b, action_dim=a_dim)
    # the same draws, in the documented order: each episode's initial actions, then one noise per step
    gens = [torch.Generator().manual_seed(s) for s in seeds]
    init = torch.stack([torch.randn((h, a_dim), generator=x) for x in gens])
    noises = [torch.stack([torch.randn((h, a_dim), generator=x) for x in gens]) for _ in range(b.opt_steps)]
    want = _port_of_gdplanner_plan(model, z0, zg, init, noises, b)
    assert torch.equal(got.actions, want)
    assert not torch.equal(want, init) and (got.steps_run == 4).all()


def test_gd_oracle_every_eval_every_steps_and_batch_stop():
    model = PointMassModel()
    p0 = torch.tensor([[2.0, 3.0], [7.0, 1.0], [5.0, 5.0], [1.0, 1.0]])
    z0, zg = _pm_latents(model, p0, p0 + 1.0)
    calls = []

    def oracle(plans, idx):
        calls.append(list(idx))
        return np.array([i != 3 or len(calls) >= 2 for i in idx])  # episode 3 succeeds from the 2nd call on

    b = Budget("g", goal_H=2, opt_steps=8, max_iter=1, planner="gd", eval_every=3)
    gens = [torch.Generator().manual_seed(i) for i in range(4)]
    # "episode": steps 0, 3 (6 would follow, but episode 3 stops at 3); each episode stops on its own success
    r = gd_plan(model, z0, zg, gens, b, action_dim=10, oracle=oracle)
    assert calls == [[0, 1, 2, 3], [3]] and list(r.steps_run) == [1, 1, 1, 4] and r.oracle_stopped.all()
    # "batch" (groups): episodes 0-2 share a group with 3 and wait for it; the oracle after the last step is skipped
    calls.clear()
    r = gd_plan(model, z0, zg, [torch.Generator().manual_seed(i) for i in range(4)], b, action_dim=10,
                oracle=oracle, groups=[0, 0, 0, 0])
    assert calls == [[0, 1, 2, 3], [0, 1, 2, 3]] and list(r.steps_run) == [4] * 4
    calls.clear()
    b7 = Budget("g", goal_H=2, opt_steps=7, max_iter=1, planner="gd", eval_every=3)
    r = gd_plan(model, z0, zg, [torch.Generator().manual_seed(i) for i in range(4)], b7, action_dim=10,
                oracle=lambda p, i: np.zeros(len(i), bool) if not calls.append(list(i)) else None)
    assert len(calls) == 2 and list(r.steps_run) == [7] * 4 and not r.oracle_stopped.any()  # steps 0 and 3; 6 is the last


# ---- MPPI ---------------------------------------------------------------------------------------

def test_mppi_update_weights_the_elites_exponentially_with_momentum():
    b = Budget("m", goal_H=1, opt_steps=1, max_iter=1, planner="mppi", samples=4, topk=3, mppi_temperature=0.5,
               momentum=0.25, min_std=0.01, max_std=5.0)
    elites = torch.tensor([[[[1.0]], [[3.0]], [[-2.0]]]])  # (E=1, K=3, H=1, A=1)
    cost = torch.tensor([[0.1, 0.6, 1.1]])
    w = np.exp(-0.5 * (np.array([0.1, 0.6, 1.1]) - 0.1))
    w /= w.sum()
    wm = float(w @ np.array([1.0, 3.0, -2.0]))
    sd = float(np.sqrt(w @ (np.array([1.0, 3.0, -2.0]) - wm) ** 2))
    mean, std = mppi_update(torch.tensor([[[2.0]]]), elites, cost, b)
    assert mean.item() == pytest.approx(0.25 * 2.0 + 0.75 * wm, rel=1e-6)
    assert std.item() == pytest.approx(sd, rel=1e-6)
    _, clamped = mppi_update(torch.zeros(1, 1, 1), elites, cost, Budget(**{**b.to_dict(), "max_std": 0.5}))
    assert clamped.item() == 0.5


def test_mppi_reaches_toy_goals_and_draws_only_from_episode_generators():
    model = PointMassModel()
    p0 = torch.tensor([[2.0, 3.0], [7.0, 1.0]])
    z0, zg = _pm_latents(model, p0, p0 + torch.tensor([[1.5, -1.0], [-2.0, 2.0]]))
    b = Budget("m", goal_H=2, opt_steps=6, max_iter=1, planner="mppi", samples=64, topk=8, mppi_temperature=1000.0)
    torch.manual_seed(0)
    r1 = mppi_plan(model, z0, zg, [torch.Generator().manual_seed(i) for i in range(2)], b, action_dim=10)
    torch.manual_seed(1)  # the global generator plays no part
    r2 = mppi_plan(model, z0, zg, [torch.Generator().manual_seed(i) for i in range(2)], b, action_dim=10)
    assert torch.equal(r1.actions, r2.actions)
    first = mppi_plan(model, z0, zg, [torch.Generator().manual_seed(i) for i in range(2)],
                      Budget(**{**b.to_dict(), "opt_steps": 1}), action_dim=10)
    assert np.all(r1.final_cost < first.final_cost)


def test_get_planner_knows_the_three():
    from mbq.errors import UnknownNameError
    from mbq.plan.cem import cem_plan

    assert get_planner("cem") is cem_plan and get_planner("gd") is gd_plan and get_planner("mppi") is mppi_plan
    with pytest.raises(UnknownNameError, match="valid: cem, gd, mppi"):
        get_planner("beam")


# ---- determinism and devices ---------------------------------------------------------------------

def _wall_specs(n, seed=1):
    from mbq.env import sample_start_goal

    return [EpisodeSpec.wall(*sample_start_goal(np.random.default_rng([seed, e]), None), 32, 30,
                             episode_noise_seed("wall", seed, e)) for e in range(n)]


PLANNER_CASES = [
    Budget("g", goal_H=2, opt_steps=3, max_iter=2, planner="gd", eval_every=1, oracle_stop="episode"),
    Budget("gz", goal_H=2, opt_steps=2, max_iter=2, planner="gd", sample_type="zero"),
    Budget("m", goal_H=2, opt_steps=2, max_iter=2, samples=24, topk=4, planner="mppi", oracle_stop="episode"),
]


@pytest.mark.parametrize("b", PLANNER_CASES, ids=lambda b: b.name)
def test_tiny_model_outcomes_do_not_depend_on_the_batch(b):
    from mbq.model import build_model

    model = build_model("tiny", seed=3)
    specs = _wall_specs(4)
    full = [(r.final_state, r.cem_steps, r.signals["div_visual_emb"]) for r in plan_episodes(model, specs, b)]
    rev = [(r.final_state, r.cem_steps, r.signals["div_visual_emb"]) for r in plan_episodes(model, specs[::-1], b)]
    assert rev[::-1] == full
    one = plan_episodes(model, [specs[2]], b)[0]
    assert (one.final_state, one.cem_steps, one.signals["div_visual_emb"]) == full[2]
    assert len({f[0] for f in full}) == 4


@pytest.mark.parametrize("b", [*PLANNER_CASES, Budget("c", goal_H=2, opt_steps=2, max_iter=2, samples=24, topk=4,
                                                     oracle_stop="batch")], ids=lambda b: b.name)
def test_planners_name_every_tensor_device(b):
    """Under a default device of 'meta' a tensor made without an explicit device would have no data."""
    from mbq.model import build_model

    model = build_model("tiny", seed=3)
    specs = _wall_specs(2)
    want = [r.final_state for r in plan_episodes(model, specs, b)]
    torch.set_default_device("meta")
    try:
        got = [r.final_state for r in plan_episodes(model, specs, b)]
    finally:
        torch.set_default_device(None)
    assert got == want


# ---- mbq bench --planners ----------------------------------------------------------------------

def test_bench_planners_prints_each_planner_at_its_budget():
    import json

    from typer.testing import CliRunner

    from mbq.cli import app

    res = CliRunner().invoke(app, ["bench", "--planners", "--model", "tiny", "--quick", "--json"])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.stdout)["planners"]
    assert [r["planner"] for r in rows] == ["cem", "gd", "mppi"] and rows[0]["time_vs_first"] == 1.0
    assert all(r["s_per_episode"] > 0 and 0 <= r["success_rate"] <= 1 and r["episodes"] == 2 for r in rows)
    out = CliRunner().invoke(app, ["bench", "--planners", "--model", "tiny", "--quick", "--episodes", "1"]).stdout
    assert "Planners at their shipped budgets" in out and "gd_quick" in out and "time vs first" in out


# ---- gradients through quantized variants --------------------------------------------------------

@pytest.mark.parametrize("name", ["uniform_int4", "mixed_int4", "w8a8"])
def test_packed_and_w8a8_variants_give_finite_nonzero_action_gradients(tmp_path, name):
    from mbq.model import build_model
    from mbq.quant import load_artifact, resolve_variant, write_artifact
    from mbq.quant.w8a8 import count_w8a8_layers

    model = build_model("tiny", seed=3).eval()
    q = load_artifact(write_artifact(model, resolve_variant(name, model), tmp_path / "a").folder, model)
    assert (count_w8a8_layers(q) > 0) == (name == "w8a8")
    g = torch.Generator().manual_seed(7)
    img = torch.randint(0, 256, (3, q.img_size, q.img_size, 3), dtype=torch.uint8, generator=g)
    pro = torch.rand((3, 2), generator=g) * 40 + 10
    with torch.inference_mode():  # as the planner encodes: inference tensors, copied by gd_step
        z0, zg = q.encode(img, pro), q.encode(img.flip(0), pro.flip(0))
    a = torch.randn((3, 2, q.frameskip * q.action_dim), generator=g)
    b = Budget("g", goal_H=2, opt_steps=1, max_iter=1, planner="gd", lr=1.0)
    new, cost = gd_step(q, z0, zg, a, torch.zeros_like(a), b)
    grad = a - new
    assert torch.isfinite(grad).all() and (grad.abs().sum(dim=(1, 2)) > 0).all()
    # the straight-through estimator changes no forward value
    with torch.inference_mode():
        want = q.rollout(z0, a).visual
    with torch.enable_grad():
        got = q.rollout(Latent(z0.visual.clone(), z0.proprio.clone()), a.clone().requires_grad_(True)).visual
    assert torch.equal(got.detach(), want)


def test_gd_outcomes_do_not_depend_on_the_thread_count():
    from mbq.model import build_model

    model = build_model("tiny", seed=3)
    specs = _wall_specs(3)
    b = PLANNER_CASES[0]
    before = torch.get_num_threads()
    try:
        out = []
        for n in (1, 2):
            torch.set_num_threads(n)
            out.append([(r.final_state, r.signals["div_visual_emb"]) for r in plan_episodes(model, specs, b)])
    finally:
        torch.set_num_threads(before)
    assert out[0] == out[1]
