"""Tests for ncactl.ddqn (docs/method.md section 4): the double-DQN target, stored transitions, loop."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from ncactl import ddqn, records
from ncactl.ddqn import epsilon, polyak, td_targets, train_ddqn
from ncactl.env_facts import ENV_INFO
from ncactl.envs import EnvPool
from ncactl.nca import NCA
from ncactl.pool import LatticePool, random_lattices
from ncactl.replay import ReplayMemory
from ncactl.seeding import EVAL_SEED_OFFSET

B, N = 3, 3  # transitions, lattice configurations per transition
GAMMA = 0.9
REWARD = torch.tensor([1.0, 0.5, -2.0])
DONE = torch.tensor([0.0, 1.0, 0.0])  # the middle transition is terminal


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def fresh_state(spec, seed: int = 0) -> dict[str, torch.Tensor]:
    nca = NCA(spec.nca, 4, 2, gen(seed))
    return nca.snapshot()


def inputs(spec, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(after_s [B*N, 1, C, H, W], next_obs [B*N, 1, 4]), rows transition-major."""
    after_s = random_lattices(B * N, spec.nca, gen(seed)).unsqueeze(1)
    next_obs = (torch.rand(B, 4, generator=gen(seed + 1)) * 2 - 1).repeat_interleave(N, 0).unsqueeze(1)
    return after_s, next_obs


def by_hand(q_policy: torch.Tensor, q_target: torch.Tensor) -> torch.Tensor:
    """Eq. 8 with (1 - done), written out with loops: q_* [B*N, A] -> y [B]."""
    y = []
    for b in range(B):
        total = 0.0
        for i in range(N):
            row = b * N + i
            total += float(q_target[row, int(q_policy[row].argmax())])
        y.append(float(REWARD[b]) + (1.0 - float(DONE[b])) * GAMMA * total / N)
    return torch.tensor(y)


# ----------------------------------------------------------------------------- td_targets

def test_td_targets_with_known_q_values(make_spec, monkeypatch):
    """Q tables per lattice row; policy and target ranks disagree, so max != double-DQN."""
    spec = make_spec()
    policy, target = NCA(spec.nca, 4, 2, gen(0)), NCA(spec.nca, 4, 2, gen(1))
    q_policy = torch.tensor([[1.0, 2.0], [3.0, 0.0], [0.0, 5.0],
                             [9.0, 1.0], [1.0, 9.0], [2.0, 1.0],
                             [0.0, 1.0], [4.0, 3.0], [5.0, 6.0]])
    q_target = torch.tensor([[10.0, -1.0], [7.0, 30.0], [2.0, 4.0],
                             [5.0, 5.0], [8.0, 1.0], [0.0, 3.0],
                             [6.0, -6.0], [1.0, 2.0], [3.0, 0.5]])
    after_s, next_obs = inputs(spec)
    calls = []

    def fake(params, x, obs, nca, generator, update_noise=0.0):
        calls.append((x, obs))
        tables = []
        for p in range(x.shape[1]):  # identify each population member by its weights
            if torch.equal(params["hidden_w"][p], policy.params["hidden_w"].detach()):
                tables.append(q_policy)
            elif torch.equal(params["hidden_w"][p], target.params["hidden_w"].detach()):
                tables.append(q_target)
            else:
                raise AssertionError("unknown parameter set")
        return x, torch.stack(tables, dim=1)

    monkeypatch.setattr(ddqn, "run_env_step", fake)
    y = td_targets(policy, target, after_s, next_obs, REWARD, DONE, GAMMA, N, gen(0))
    assert len(calls) == 1
    x, obs = calls[0]
    for p in range(x.shape[1]):  # both networks look at s' with the lattices after s
        assert torch.equal(x[:, p], after_s[:, 0]) and torch.equal(obs[:, p], next_obs[:, 0])
    assert y.shape == (B,)
    assert torch.allclose(y, by_hand(q_policy, q_target))
    assert y[1] == REWARD[1]  # terminal: no bootstrap
    plain_max = REWARD[0] + GAMMA * q_target[:N].max(dim=1).values.mean()
    assert not torch.isclose(y[0], plain_max)  # it is double DQN, not max over the target


def hand_set(nca: NCA, weight: float, bias: float) -> None:
    """Q(a) = q_scale * (0.5 * weight * x[0 at output cell a] + bias) after one env step.

    Every layer zero: f does nothing, the attention gate is sigmoid(0) = 0.5, and the readout
    sees channel 0, which the (unclamped) output cells keep from the lattice after s.
    """
    with torch.no_grad():
        for param in nca.params.values():
            param.zero_()
        nca.params["readout_w"][0, 0] = weight
        nca.params["readout_b"][0] = bias


@pytest.mark.parametrize("pre", [True, False], ids=["pre", "no-pre"])
def test_td_targets_with_hand_set_ncas(make_spec, pre):
    spec = make_spec({"nca": {"pre_process": pre, "post_process": True, "fire_rate": 1.0}})
    policy, target = NCA(spec.nca, 4, 2, gen(0)), NCA(spec.nca, 4, 2, gen(1))
    hand_set(policy, 1.0, 0.1)
    hand_set(target, -1.0, -0.2)  # reversed ranking: double DQN picks the target's worst action
    after_s, next_obs = inputs(spec, seed=5)
    rows, cols = policy.output_cells[:, 0], policy.output_cells[:, 1]
    at_outputs = after_s[:, 0, 0][:, rows, cols]  # channel 0 at the output cells [B*N, A]
    q = spec.nca.q_scale
    expected = by_hand(q * (0.5 * at_outputs + 0.1), q * (-0.5 * at_outputs - 0.2))
    y = td_targets(policy, target, after_s, next_obs, REWARD, DONE, GAMMA, N, gen(3))
    assert torch.allclose(y, expected, atol=1e-6)
    assert y[1] == REWARD[1]
    same_lattices = td_targets(policy, target, after_s, next_obs, REWARD, DONE, GAMMA, N, gen(4))
    assert torch.allclose(same_lattices, y, atol=1e-6)  # fire rate 1: no dependence on the mask


def test_polyak_moves_the_target_by_tau(make_spec):
    spec = make_spec()
    policy, target = NCA(spec.nca, 4, 2, gen(0)), NCA(spec.nca, 4, 2, gen(1))
    before = {k: v.detach().clone() for k, v in target.params.items()}
    polyak(target, policy, 0.1)
    for name, param in target.params.items():
        assert torch.allclose(param, before[name] + 0.1 * (policy.params[name] - before[name]))


def test_epsilon_schedule_is_linear(make_spec):
    d = make_spec({"ddqn": {"eps_start": 1.0, "eps_end": 0.2, "eps_steps": 4}}).ddqn
    assert [epsilon(s, d) for s in range(7)] == pytest.approx([1.0, 0.8, 0.6, 0.4, 0.2, 0.2, 0.2])


# ----------------------------------------------------------------------------- the training loop

def test_loop_logs_and_validates_on_schedule(tiny_spec):
    calls: list[tuple[int, dict]] = []
    result = train_ddqn(tiny_spec, 0, fresh_state(tiny_spec), log=lambda s, v: calls.append((s, dict(v))))
    d = tiny_spec.ddqn
    assert [s for s, v in calls if records.TRAIN_TD_LOSS in v] == list(range(1, d.steps + 1))
    assert [s for s, v in calls if records.VALIDATION_SCORE in v] == [3, 6] == result.curve_steps
    assert [v[records.VALIDATION_SCORE] for _, v in calls if records.VALIDATION_SCORE in v] == result.curve_scores
    assert len(result.evals) == 2 * d.validate_episodes
    assert [(row.step, row.episode) for row in result.evals] == [(s, e) for s in (3, 6) for e in range(d.validate_episodes)]
    for row in result.evals:
        assert row.env_seed >= EVAL_SEED_OFFSET  # never a training seed
        assert 1 <= row.length <= tiny_spec.env.max_steps and row.score == row.length  # CartPole: steps survived
    assert set(result.state) == set(result.best_state) == set(fresh_state(tiny_spec))
    assert result.nonfinite_replaced == 0


def test_lunarlander_runs_with_returns_as_scores(make_spec):
    spec = make_spec({"env": {"id": "LunarLander-v3"}, "nca": {"height": 8, "width": 8},
                      "ddqn": {"env_pool": 2, "steps": 3}})
    start = NCA(spec.nca, 8, 4, gen(0)).snapshot()
    result = train_ddqn(spec, 0, start)
    assert result.curve_steps == [3]
    scores = [e.score for e in result.evals]
    assert all(1 <= e.length <= spec.env.max_steps for e in result.evals)
    assert any(e.score != e.length for e in result.evals)  # a return, not a length
    assert result.curve_scores == [pytest.approx(sum(scores) / len(scores))]


def test_same_seed_same_run_different_seed_differs(tiny_spec):
    start = fresh_state(tiny_spec)
    a = train_ddqn(tiny_spec, 7, start)
    b = train_ddqn(tiny_spec, 7, start)
    c = train_ddqn(tiny_spec, 8, start)
    assert a.curve_steps == b.curve_steps and a.curve_scores == b.curve_scores and a.evals == b.evals
    assert all(torch.equal(a.state[k], b.state[k]) for k in a.state)
    assert any(not torch.equal(a.state[k], c.state[k]) for k in a.state)
    assert [e[2] for e in a.evals] != [e[2] for e in c.evals]  # validation seeds follow the run seed
    assert all(torch.equal(start[k], fresh_state(tiny_spec)[k]) for k in start)  # input untouched


def cartpole_step(state: np.ndarray, action: int) -> tuple[np.ndarray, bool]:
    env = CartPoleEnv()
    env.reset(seed=0)
    env.state = state.astype(np.float64)
    obs, _, terminated, _, _ = env.step(action)
    env.close()
    return obs, terminated


def test_stored_transitions_follow_cartpole_physics(make_spec, monkeypatch):
    """No autoreset transition reaches the memory.

    CartPole's observation is its whole state, so every stored transition must be one Euler step
    of the physics from its obs under its action. A transition whose next_obs were a fresh reset
    (the autoreset step of a vector env, or a pool slot read after its reset) would not be. The
    done flag must be the physics' termination, and no transition may start from a fallen pole.
    """
    # episodes capped at 20 steps and exploring all run: random episodes both fall and reach the cap
    spec = make_spec({"env": {"max_steps": 20},
                      "ddqn": {"steps": 100, "env_pool": 2, "validate_every": 1000, "eps_steps": 100}})
    stored: list[tuple] = []
    truncations: list[bool] = []
    add, env_step = ReplayMemory.add, EnvPool.step

    def record(self, obs, action, reward, next_obs, done, lattice=None, outcomes=None, discount=0.0, history=None):
        stored.append((np.array(obs), int(action), float(reward), np.array(next_obs), bool(done)))
        add(self, obs, action, reward, next_obs, done, lattice, outcomes, discount, history)

    def spy(self, slot, action):
        out = env_step(self, slot, action)
        truncations.append(out[3] and not out[2])
        return out

    monkeypatch.setattr(ReplayMemory, "add", record)
    monkeypatch.setattr(EnvPool, "step", spy)
    train_ddqn(spec, 0, fresh_state(spec))
    scale = ENV_INFO["CartPole-v1"].obs_scale.astype(np.float64)
    limits = CartPoleEnv()
    x_max, theta_max = limits.x_threshold + 1e-6, limits.theta_threshold_radians + 1e-6
    assert len(stored) >= spec.ddqn.batch + spec.ddqn.steps
    for obs, action, reward, next_obs, done in stored:
        state, reached = obs * scale, next_obs * scale
        assert abs(state[0]) <= x_max and abs(state[2]) <= theta_max  # not a terminal state
        physics, fell = cartpole_step(state, action)
        assert np.allclose(reached, physics, atol=1e-4), (state, action, reached, physics)
        assert done == fell and reward == 1.0
    assert sum(t[4] for t in stored) >= 2 and sum(truncations) >= 2  # both kinds of episode end


@pytest.mark.parametrize("lr", [1e30])
def test_absurd_learning_rate_raises_training_diverged(make_spec, lr):
    spec = make_spec({"ddqn": {"lr": lr, "grad_clip": 1e30}})
    with pytest.raises(records.TrainingDiverged):
        train_ddqn(spec, 0, fresh_state(spec))


def test_nan_in_the_initial_state_raises_training_diverged(make_spec, arch):
    spec = make_spec({"nca": arch})
    state = NCA(spec.nca, 4, 2, gen(0)).snapshot()
    name = "readout_b" if arch["post_process"] else "update_b"
    state[name][0] = float("nan")
    with pytest.raises(records.TrainingDiverged):
        train_ddqn(spec, 0, state)


@pytest.mark.parametrize("next_lattice", ["same", "after"])
def test_next_state_is_evaluated_on_the_chosen_lattices(make_spec, monkeypatch, next_lattice):
    """``same`` (docs/method.md): s' starts from the L_i that evaluated s; ``after``: from the lattices after s."""
    spec = make_spec({"ddqn": {"steps": 2, "next_lattice": next_lattice}})
    learn_calls, target_calls = [], []
    real_step, real_targets = ddqn.run_env_step, ddqn.td_targets
    rows = spec.ddqn.batch * spec.ddqn.lattices

    def step(params, x, obs, nca, generator, update_noise=0.0):
        out = real_step(params, x, obs, nca, generator, update_noise)
        if x.shape[0] == rows and x.shape[1] == 1 and torch.is_grad_enabled():
            learn_calls.append((x.detach().clone(), out[0].detach().clone()))
        return out

    def targets(policy, target, lattices, *args):
        target_calls.append(lattices.clone())
        return real_targets(policy, target, lattices, *args)

    monkeypatch.setattr(ddqn, "run_env_step", step)
    monkeypatch.setattr(ddqn, "td_targets", targets)
    train_ddqn(spec, 0, fresh_state(spec))
    assert len(learn_calls) == len(target_calls) == 2
    for (before, after), used in zip(learn_calls, target_calls, strict=True):
        expected = before if next_lattice == "same" else after
        assert torch.equal(used, expected)
        assert not torch.equal(before, after)  # the two choices differ, so the test can tell


def test_per_tensor_normalisation_gives_unit_norm_gradients_and_clip_bounds_the_total(make_spec):
    from ncactl.ddqn import condition_gradients

    spec = make_spec({"ddqn": {"grad_norm": "per_tensor"}}).ddqn
    params = [torch.nn.Parameter(torch.zeros(3, 4)), torch.nn.Parameter(torch.zeros(5))]
    params[0].grad, params[1].grad = torch.full((3, 4), 7.0), torch.full((5,), 1e-3)
    condition_gradients(params, spec)
    assert [round(float(p.grad.norm()), 5) for p in params] == [1.0, 1.0]
    params[0].grad, params[1].grad = torch.full((3, 4), 7.0), torch.full((5,), 1e-3)
    condition_gradients(params, make_spec({"ddqn": {"grad_clip": 2.0}}).ddqn)
    assert float(torch.cat([p.grad.flatten() for p in params]).norm()) == pytest.approx(2.0, rel=1e-5)


def test_td_error_loss_mse_and_huber_by_hand():
    from ncactl.ddqn import td_error_loss

    q_taken = torch.tensor([[1.0, 3.0], [0.5, -2.0]])  # [B=2, N=2]
    q_star = torch.tensor([1.5, 0.0])
    errors = q_taken - q_star.unsqueeze(1)  # [[-0.5, 1.5], [0.5, -2.0]]
    mse = errors.square().mean(dim=0).sum()
    huber = torch.where(errors.abs() < 1, 0.5 * errors.square(), errors.abs() - 0.5).mean(dim=0).sum()
    assert float(td_error_loss(q_taken, q_star, "mse")) == pytest.approx(float(mse))
    assert float(td_error_loss(q_taken, q_star, "huber")) == pytest.approx(float(huber))
    assert float(huber) < float(mse)


@pytest.mark.parametrize("clip", [None, (-1.0, 0.0)])
def test_target_clip_clamps_every_td_target_into_its_range(make_spec, monkeypatch, clip):
    """Targets from td_targets outside [-1, 0] reach the loss clamped with ``target_clip``, as they are without."""
    spec = make_spec({"ddqn": {"steps": 3, "target_clip": clip}})
    raw = torch.linspace(-3.0, 3.0, spec.ddqn.batch)
    seen = []

    def targets(*args):
        return raw.clone()

    real_loss = ddqn.td_error_loss

    def loss(q_taken, q_star, kind):
        seen.append(q_star.clone())
        return real_loss(q_taken, q_star, kind)

    monkeypatch.setattr(ddqn, "td_targets", targets)
    monkeypatch.setattr(ddqn, "td_error_loss", loss)
    train_ddqn(spec, 0, fresh_state(spec))
    assert len(seen) == 3
    expected = raw if clip is None else raw.clamp(*clip)
    for q_star in seen:
        assert torch.equal(q_star, expected)


def test_advantage_correction_is_alpha_times_the_taken_actions_gap_to_the_best():
    q_s = torch.tensor([[[0.0, -0.5], [-0.2, -0.1]],    # transition 0, lattices 0 and 1
                        [[1.0, 3.0], [2.0, 2.0]]])      # transition 1
    action = torch.tensor([1, 0])
    expected = 0.5 * torch.tensor([[0.5, 0.0], [2.0, 0.0]])
    assert torch.allclose(ddqn.advantage_correction(q_s, action, 0.5), expected)


@pytest.mark.parametrize("alpha", [0.0, 0.9])
def test_advantage_learning_lowers_each_lattices_target_by_the_taken_actions_gap(make_spec, monkeypatch, alpha):
    """With alpha the loss sees Q* - alpha * (max_b Q(s, b, L_i) - Q(s, a, L_i)) per lattice; with 0 the plain Q*."""
    spec = make_spec({"ddqn": {"advantage_learning": alpha}})
    b, n = spec.ddqn.batch, spec.ddqn.lattices
    policy = NCA(spec.nca, 4, 2, torch.Generator().manual_seed(0))
    target = copy.deepcopy(policy)
    optimiser = torch.optim.AdamW(policy.parameters(), lr=spec.ddqn.lr)
    pool = LatticePool(spec.ddqn.lattice_pool, spec.nca, torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(2)
    action = torch.randint(0, 2, (b,), generator=g)
    batch = (torch.rand(b, 4, generator=g), action, torch.zeros(b), torch.rand(b, 4, generator=g), torch.zeros(b))
    raw = torch.linspace(-1.0, 0.0, b)
    seen = {}
    real_step, real_loss = ddqn.run_env_step, ddqn.td_error_loss

    def step(*args, **kwargs):
        after, q = real_step(*args, **kwargs)
        seen["q_s"] = q.detach()[:, 0].view(b, n, -1)
        return after, q

    def loss(q_taken, q_star, kind):
        seen["q_star"] = q_star.clone()
        return real_loss(q_taken, q_star, kind)

    monkeypatch.setattr(ddqn, "run_env_step", step)
    monkeypatch.setattr(ddqn, "td_targets", lambda *args: raw.clone())
    monkeypatch.setattr(ddqn, "td_error_loss", loss)
    ddqn.learn(policy, target, optimiser, pool, batch, None, spec, torch.Generator().manual_seed(3), 1)
    q_s = seen["q_s"]
    taken = q_s.gather(2, action.view(b, 1, 1).expand(b, n, 1)).squeeze(2)
    gap = q_s.amax(dim=2) - taken
    assert bool((gap > 0).any())  # some taken actions are not the greedy ones, so the test can fail
    expected = raw if alpha == 0.0 else raw.unsqueeze(1) - alpha * gap
    assert torch.equal(seen["q_star"], expected)


@pytest.mark.parametrize("alpha", [0.0, 0.5])
@pytest.mark.parametrize("network", ["nca", "mlp"])
def test_the_td_loss_in_cell_units_is_the_q_loss_over_q_scale_squared(make_spec, monkeypatch, network, alpha):
    """td_units cell fits Q / q_scale to Q* / q_scale: for the NCA the loss, and the gradient it backpropagates,
    are the q-units ones / q_scale^2 on the same batch and draws (bound penalty off, no clip, so nothing else
    enters), with and without advantage learning; the mean Q taken stays in Q's units; the mlp has no output
    cells, so for it nothing changes."""
    scale = 50.0
    seen, real_condition = {}, ddqn.condition_gradients

    def condition(parameters, spec):
        parameters = list(parameters)
        seen["grads"] = [p.grad.clone() for p in parameters if p.grad is not None]
        return real_condition(parameters, spec)

    monkeypatch.setattr(ddqn, "condition_gradients", condition)
    runs = {}
    for units in ("q", "cell"):
        spec = make_spec({"nca": {"network": network, "q_scale": scale, "bound_weight": 0.0},
                          "ddqn": {"td_units": units, "advantage_learning": alpha, "grad_clip": 1e30},
                          **({"pretrain": {"method": "none"}} if network == "mlp" else {})})
        b = spec.ddqn.batch
        policy = NCA(spec.nca, 4, 2, torch.Generator().manual_seed(0))
        target = copy.deepcopy(policy)
        optimiser = torch.optim.AdamW(policy.parameters(), lr=spec.ddqn.lr)
        pool = LatticePool(spec.ddqn.lattice_pool, spec.nca, torch.Generator().manual_seed(1))
        g = torch.Generator().manual_seed(2)
        batch = (torch.rand(b, 4, generator=g), torch.randint(0, 2, (b,), generator=g),
                 100.0 * torch.rand(b, generator=g), torch.rand(b, 4, generator=g), torch.zeros(b))
        loss, q_mean = ddqn.learn(policy, target, optimiser, pool, batch, None, spec,
                                  torch.Generator().manual_seed(3), 1)
        runs[units] = (loss, q_mean, seen["grads"])
    (q_loss, q_mean, q_grads), (cell_loss, cell_mean, cell_grads) = runs["q"], runs["cell"]
    assert cell_mean == q_mean and q_loss > 1.0
    factor = scale ** -2 if network == "nca" else 1.0
    assert cell_loss == pytest.approx(q_loss * factor, rel=1e-5)
    assert len(cell_grads) == len(q_grads) > 0
    for cell, q in zip(cell_grads, q_grads, strict=True):
        torch.testing.assert_close(cell, q * factor, rtol=1e-4, atol=1e-12)


@pytest.mark.parametrize("overrides", [{"control": "es"}, {"stage": "pretrain"},
                                       {"nca": {"network": "mlp"}, "pretrain": {"method": "none"}}])
def test_td_units_is_left_out_of_run_ids_where_it_does_nothing(make_spec, overrides):
    from ncactl.store import run_id, training_key

    def ids(units: str) -> tuple[str, str]:
        spec = make_spec({**overrides, "ddqn": {"td_units": units}})
        return run_id(spec, 0), training_key(spec, 0)

    assert ids("cell") == ids("q")


def test_td_units_cell_changes_the_run_id_of_an_nca_ddqn_run(make_spec):
    from ncactl.store import run_id, training_key

    q, cell = make_spec({"ddqn": {"td_units": "q"}}), make_spec({"ddqn": {"td_units": "cell"}})
    assert run_id(q, 0) != run_id(cell, 0) and training_key(q, 0) != training_key(cell, 0)
    assert run_id(q, 0) == run_id(make_spec(), 0)  # the default keeps every stored id
