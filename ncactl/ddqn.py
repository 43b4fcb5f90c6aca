"""Double DQN control training of an NCA (docs/method.md section 4, the thesis's Appendix A).

One loop, read top to bottom. Per optimisation step:

1. act: take a state from the environment pool and a lattice from the lattice pool, run K
   epsilon-greedy environment steps (the lattice persists), store the transitions, write the
   lattice back;
2. learn: sample B transitions (a fixed share from the early memory), pair each with N lattice
   configurations from the pool, all folded into one batch of B*N lattices, and regress
   ``Q_policy(s, a, L_i)`` on the target of eq. 8,
   ``r + (1 - done) * gamma * mean_i Q_target(s', argmax_a' Q_policy(s', a', L_i), L_i)``, with
   the same configurations ``L_i`` that evaluated ``s`` (docs/method.md; option ``next_lattice:
   after`` starts s' from the lattice after processing s instead, the Bellman backup of a
   recurrent controller whose memory is the lattice).
   Q* is optionally clamped to the reward's value range (``target_clip``), and optionally
   lowered by ``advantage_learning`` alpha times the taken action's gap to the best,
   ``max_b Q(s, b, L_i) - Q(s, a, L_i)`` (the policy's detached Q on each lattice).
   The loss is the MSE (or Huber, ``td_loss``) summed over the N lattices, in Q's units or the
   output cell's (``td_units``: Q / q_scale against Q* / q_scale), plus the bound penalty;
   gradients norm-clipped (or normalised per tensor, ``grad_norm``); AdamW; Polyak averaging
   (tau) of the target network after every step;
3. validate every V steps: greedy, fresh resets, fresh lattices, up to max_steps.

Which lattices act and learn is the option ``lattice_regime`` (docs/method.md section 4):

- ``acting`` (default; the method and the thesis's listing): acting lattices live K steps and go
  back to the pool; the B*N learning lattices are not written back;
- ``pool`` (CODE_VERSION 0.2.0-0.3.0): as ``acting``, but the learning lattices, driven by
  unrelated replay observations, are written back too;
- ``persistent``: each environment-pool slot keeps one lattice for its whole episode (a fresh one
  after a reset), so acting sees a coherent history as validation does; each transition stores the
  lattice that preceded its observation, learning evaluates ``Q(s, a, L_s)`` on it plus N-1 pool
  configurations, and the pool holds the latest acting lattices. With ``burn_in`` m the stored
  lattice is refreshed first: the current weights re-run the m observations before s from the
  lattice that preceded them (:mod:`ncactl.burn_in`).

The network can also be the ``mlp`` control (``nca.network``): the same loop, replay, targets,
epsilon and validation, with the lattice passed through untouched.

Epsilon follows a linear schedule from ``eps_start`` to ``eps_end`` over ``eps_steps``
optimisation steps (the thesis gives none; Variengien decays 0.999 per transition, which reaches
0.05 after ~3000 transitions: about the same length).
"""

from __future__ import annotations

import copy
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ncactl import records
from ncactl.burn_in import SlotHistory, refresh_lattices
from ncactl.checkpoint import Checkpoint, CheckpointMismatch, capture, restore, tensors_of
from ncactl.env_facts import CARTPOLE_X_LIMIT
from ncactl.envs import EnvPool, scale_observation
from ncactl.evaluate import run_episodes
from ncactl.machine import cpu_model
from ncactl.nca import NCA, bound_penalty, build_nca, run_env_step, stack_params
from ncactl.nstep import NStepAccumulator
from ncactl.pool import LatticePool, random_lattices
from ncactl.records import EvalRow, TrainingResult
from ncactl.replay import ReplayMemory
from ncactl.seeding import episode_seeds, numpy_rng, torch_generator
from ncactl.specs import RunSpec


def learning_reward(d, env_reward: float, terminated: bool, next_obs: np.ndarray) -> float:
    """The reward stored for learning under ``d.reward`` (DDQNSpec); ``next_obs`` raw, CartPole's x first."""
    if d.reward == "env":
        return env_reward
    if terminated:
        return -1.0
    if d.reward == "failure":
        return 0.0
    return -(1.0 - d.gamma) * float(np.sin(np.pi * next_obs[0] / (2 * CARTPOLE_X_LIMIT))) ** 2


def every_outcome(envs: EnvPool, slot: int, n_actions: int, spec: RunSpec) -> tuple[np.ndarray, ...]:
    """Every action's step from the slot's state, the slot left as it was: (scaled next_obs [A, D],
    learning reward [A], terminated [A]) as float32 (the all-actions backup)."""
    steps = [envs.peek(slot, a) for a in range(n_actions)]
    return (np.stack([scale_observation(spec.env.id, obs2) for obs2, _, _ in steps]),
            np.array([learning_reward(spec.ddqn, r, term, obs2) for obs2, r, term in steps], np.float32),
            np.array([term for _, _, term in steps], np.float32))


def epsilon(step: int, spec) -> float:
    """Linear epsilon schedule over optimisation steps."""
    fraction = min(1.0, step / spec.eps_steps)
    return spec.eps_start + fraction * (spec.eps_end - spec.eps_start)


def validate(nca: NCA, params, spec: RunSpec, episodes: int,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Greedy validation episodes, each seeded by its own env seed; returns (seeds [E], scores [E], lengths [E])."""
    seeds = episode_seeds(rng, episodes, evaluation=True)
    result = run_episodes(params, nca, spec.env.id, seeds.reshape(-1, 1), spec.env.max_steps)
    return seeds, result.score[:, 0], result.length[:, 0]


def polyak(target: NCA, policy: NCA, tau: float) -> None:
    with torch.no_grad():
        for name, param in target.params.items():
            param.lerp_(policy.params[name], tau)


def td_targets(policy: NCA, target: NCA, lattices: Tensor, next_obs: Tensor, reward: Tensor, done: Tensor,
               gamma: float | Tensor, n_lattices: int, generator: torch.Generator) -> Tensor:
    """Eq. 8 averaged over the lattice configurations, with ``(1 - done)``.

    Policy and target networks step the same lattices as a population of two (one call).

    Args:
        lattices: [B*N, 1, C, H, W] (detached) that evaluate s'; next_obs: [B*N, 1, D];
        reward, done: [B]; gamma: a float, or [B] per transition (an n-step backup's gamma^m).
        Rows are ordered transition-major: row b*N + i is transition b, lattice i.
    Returns:
        Q* [B].
    """
    with torch.no_grad():
        both = stack_params([{k: v.detach() for k, v in policy.params.items()},
                             {k: v.detach() for k, v in target.params.items()}])
        _, q = run_env_step(both, lattices.expand(-1, 2, -1, -1, -1), next_obs.expand(-1, 2, -1), policy, generator)
        greedy = q[:, 0].argmax(dim=-1, keepdim=True)  # [B*N, 1]
        q_next = q[:, 1].gather(1, greedy).view(-1, n_lattices).mean(dim=1)  # [B]
        return reward + (1.0 - done) * gamma * q_next


def all_action_targets(policy: NCA, target: NCA, start: Tensor, outcomes: tuple[Tensor, ...], gamma: float,
                       n_lattices: int, generator: torch.Generator) -> Tensor:
    """Eq. 8 for every action's own outcome from s, each evaluated on the transition's N lattices.

    Args:
        start: [B*N, 1, C, H, W] (detached), transition-major; outcomes: (next_obs [B, A, D],
            reward [B, A], done [B, A]).
    Returns:
        Q* [B, A].
    """
    next_obs, reward, done = outcomes
    b, a = reward.shape
    rest = start.shape[1:]
    lattices = start.view(b, 1, n_lattices, *rest).expand(b, a, n_lattices, *rest).reshape(-1, *rest)
    obs = next_obs.unsqueeze(2).expand(b, a, n_lattices, next_obs.shape[-1]).reshape(-1, 1, next_obs.shape[-1])
    q_star = td_targets(policy, target, lattices, obs, reward.reshape(-1), done.reshape(-1), gamma, n_lattices,
                        generator)
    return q_star.view(b, a)


def all_action_loss(q_s: Tensor, q_star: Tensor, gap_weight: float) -> Tensor:
    """The all-actions loss: value error squared plus ``gap_weight`` x the action gaps' squared error.

    ``(mean_a Q - mean_a Q*)^2 + gap_weight * mean_a ((Q_a - mean Q) - (Q*_a - mean Q*))^2`` per
    lattice, mean over transitions, summed over lattices; gap_weight 1 is the MSE over all actions.

    Args:
        q_s: [B, N, A] Q_policy(s, ., L_i); q_star: [B, A].
    """
    target = q_star.unsqueeze(1)
    value_error = q_s.mean(dim=-1) - target.mean(dim=-1)  # [B, N]
    gap_error = (q_s - q_s.mean(dim=-1, keepdim=True)) - (target - target.mean(dim=-1, keepdim=True))
    return (value_error.square() + gap_weight * gap_error.square().mean(dim=-1)).mean(dim=0).sum()


def advantage_correction(q_s: Tensor, action: Tensor, alpha: float) -> Tensor:
    """``alpha * (max_b Q(s, b) - Q(s, a))`` per lattice: what advantage learning takes off Q*.

    Args:
        q_s: [B, N, A] the policy's Q on every lattice (detached); action: long [B].
    Returns:
        [B, N], zero where the taken action is the greedy one.
    """
    taken = q_s.gather(2, action.view(-1, 1, 1).expand(-1, q_s.shape[1], 1)).squeeze(2)
    return alpha * (q_s.amax(dim=2) - taken)


def td_error_loss(q_taken: Tensor, q_star: Tensor, kind: str) -> Tensor:
    """The policy loss: per-lattice loss against Q*, mean over transitions, summed over lattices.

    Args:
        q_taken: [B, N] Q_policy(s, a, L_i); q_star: [B] (one target per transition) or [B, N].
    """
    error = q_taken - (q_star.unsqueeze(1) if q_star.dim() == 1 else q_star)
    per_entry = error.square() if kind == "mse" else F.smooth_l1_loss(error, torch.zeros_like(error), reduction="none")
    return per_entry.mean(dim=0).sum()


def condition_gradients(parameters, spec) -> None:
    """Global norm clip, or Variengien's per-tensor normalisation ``g / (|g| + 1e-8)``."""
    parameters = [p for p in parameters if p.grad is not None]
    if spec.grad_norm == "clip":
        torch.nn.utils.clip_grad_norm_(parameters, spec.grad_clip)
        return
    with torch.no_grad():
        for p in parameters:
            p.grad.div_(p.grad.norm() + 1e-8)


def learning_lattices(pool: LatticePool, stored: np.ndarray | Tensor | None, d) -> tuple[Tensor, Tensor]:
    """The B*N lattices of a learning batch, rows transition-major (row b*N + i: transition b, lattice i).

    Without stored lattices all B*N come from the pool (``fresh_lattices`` of them fresh). With the
    persistent regime's ``stored`` [B, C, H, W], lattice 0 of each transition is the one that
    preceded its observation and the other N-1 come from the pool.

    Returns:
        (pool indices of the pooled rows long [R], lattices [B*N, C, H, W]).
    """
    if stored is None:
        return pool.sample(d.batch * d.lattices, d.fresh_lattices)
    stored = torch.as_tensor(stored, device=pool.device).unsqueeze(1)  # [B, 1, C, H, W]
    pooled_rows = d.batch * (d.lattices - 1)
    if pooled_rows == 0:
        return torch.zeros(0, dtype=torch.long, device=pool.device), stored.flatten(0, 1)
    index, pooled = pool.sample(pooled_rows, min(d.fresh_lattices, pooled_rows))
    pooled = pooled.view(d.batch, d.lattices - 1, *pooled.shape[1:])
    return index, torch.cat([stored, pooled], dim=1).flatten(0, 1)


def learn(policy: NCA, target: NCA, optimiser: torch.optim.Optimizer, pool: LatticePool,
          batch: tuple[Tensor, ...], stored: np.ndarray | Tensor | None, spec: RunSpec, fire: torch.Generator,
          step: int, outcomes: tuple[Tensor, ...] | None = None,
          discount: Tensor | None = None) -> tuple[float, float]:
    """One learning step (module doc, step 2) on a transition batch; returns (TD loss, mean Q taken).

    Args:
        batch: (obs [B, D], action long [B], reward [B], next_obs [B, D], done [B]), on any device
            (moved to the pool's, where the networks are);
        stored: the persistent regime's lattices [B, C, H, W] that preceded each observation, else None;
        outcomes: the all-actions backup's (next_obs [B, A, D], reward [B, A], done [B, A]), else None;
        discount: [B] each backup's gamma^m with ``n_step`` > 1, else None (gamma).
    """
    d, n = spec.ddqn, spec.ddqn.lattices
    obs, action, reward, next_obs, done = (t.to(pool.device) for t in batch)
    index, x = learning_lattices(pool, stored, d)
    x = x.unsqueeze(1)
    after_s, q = run_env_step(policy.stacked(), x, obs.repeat_interleave(n, 0).unsqueeze(1), policy, fire)
    q_taken = q[:, 0].gather(1, action.repeat_interleave(n).unsqueeze(1)).view(d.batch, n)
    start = x if d.next_lattice == "same" else after_s
    if outcomes is not None:
        q_star = all_action_targets(policy, target, start.detach(), tuple(o.to(pool.device) for o in outcomes),
                                    d.gamma, n, fire)
    else:
        q_star = td_targets(policy, target, start.detach(), next_obs.repeat_interleave(n, 0).unsqueeze(1),
                            reward, done, d.gamma if discount is None else discount.to(pool.device), n, fire)
    if d.target_clip is not None:
        q_star = q_star.clamp(*d.target_clip)
    if d.advantage_learning:
        q_star = q_star.unsqueeze(1) - advantage_correction(q[:, 0].detach().view(d.batch, n, -1), action,
                                                            d.advantage_learning)
    q_all, q_fit = q[:, 0].view(d.batch, n, -1), q_taken
    if d.td_units == "cell" and spec.nca.network == "nca":  # Q and Q* in the output cell's units
        q_all, q_fit, q_star = q_all / spec.nca.q_scale, q_taken / spec.nca.q_scale, q_star / spec.nca.q_scale
    if outcomes is not None:
        td_loss = all_action_loss(q_all, q_star, d.gap_weight)
    else:
        td_loss = td_error_loss(q_fit, q_star, d.td_loss)
    loss = td_loss + bound_penalty(after_s, spec.nca)
    if not torch.isfinite(loss):
        raise records.TrainingDiverged(f"DDQN loss became {float(loss.detach())} at step {step}")
    optimiser.zero_grad()
    loss.backward()
    condition_gradients(policy.parameters(), d)
    optimiser.step()
    polyak(target, policy, d.tau)
    if d.lattice_regime == "pool":
        pool.put_back(index, after_s[:, 0])
    return float(td_loss.detach()), float(q_taken.detach().mean())


def resume(saved: dict, stateful: dict, result: TrainingResult,
           policy: NCA) -> tuple[int, float, list[tuple[int, dict[str, float]]]]:
    """Load a checkpoint's payload into the loop's parts and ``result``.

    Returns:
        (the first step still to run, the best validation score so far, the records logged so far).
    Raises:
        CheckpointMismatch: the saved state cannot be restored (a replayed episode went elsewhere).
    """
    try:
        restore(stateful, saved["parts"])
    except ValueError as error:
        raise CheckpointMismatch(f"the checkpoint cannot be resumed: {error}") from error
    result.curve_steps, result.curve_scores = saved["curve_steps"], saved["curve_scores"]
    result.evals = [EvalRow(*row) for row in saved["evals"]]
    # keyed by the policy's own name strings, as an uninterrupted run's are: pickle then writes
    # each name once for both weight dicts of model.pt, and the file has the same bytes
    result.best_state = {name: saved["best_state"][name] for name in policy.params}
    result.resumed_from = [*saved["resumed_from"],
                           {"step": saved["step"], "cpu": saved["cpu"], "wall_s": saved["wall_s"], **saved["facts"]}]
    return saved["step"] + 1, saved["best"], saved["logged"]


def train_ddqn(spec: RunSpec, seed: int, initial_state: dict[str, Tensor],
               log: records.Log = records.no_log,
               progress: records.Progress = records.no_progress, device: str = "cpu",
               checkpoint: Checkpoint | None = None) -> TrainingResult:
    """Train a pre-trained NCA (or the mlp control) with Double DQN; return its weights and validation curve.

    The networks, lattices and learning batches live on ``device``; every random draw is made on
    the CPU, and the returned weights are on the CPU. With ``checkpoint`` the loop saves its whole
    state when the checkpoint is due and, if the file holds this run's state, resumes from it, with
    the result an uninterrupted run gives (:mod:`ncactl.checkpoint`); ``log`` then receives the
    restored records first.

    Returns:
        the final weights, those of the best validation point, and the validation curve (every
        ``validate_every`` steps and the last) with its episodes.
    """
    d, started = spec.ddqn, time.time()
    policy = build_nca(spec, seed, initial_state).to(device)
    target = copy.deepcopy(policy)
    optimiser = torch.optim.AdamW(policy.parameters(), lr=d.lr, weight_decay=d.weight_decay)
    persistent = d.lattice_regime == "persistent"
    lattice_gen = torch_generator(seed, "lattice")
    lattices = LatticePool(d.lattice_pool, spec.nca, lattice_gen, device)
    # persistent regime: one lattice per environment-pool slot, living as long as its episode
    slot_lattices = LatticePool(d.env_pool, spec.nca, lattice_gen, device) if persistent else None
    envs = EnvPool(spec.env.id, d.env_pool, spec.env.max_steps, numpy_rng(seed, "env"))
    all_actions = d.backup == "all-actions"
    memory = ReplayMemory(policy.n_obs, d.early_memory, d.memory, d.early_fraction,
                          policy.spec_shape() if persistent else None, policy.n_actions if all_actions else None,
                          d.burn_in)
    history = SlotHistory(d.burn_in, d.env_pool, policy.n_obs) if d.burn_in else None
    backups = NStepAccumulator(d.n_step, d.gamma, d.env_pool)
    explore, replay, eval_rng = numpy_rng(seed, "explore"), numpy_rng(seed, "replay"), numpy_rng(seed, "eval")
    fire = torch_generator(seed, "fire")
    result = TrainingResult(state={}, best_state=copy.deepcopy(initial_state))
    best = -np.inf

    def act(step: int) -> float:
        """K epsilon-greedy steps from a pooled state; returns max |x| of the acting lattice."""
        slot, obs = envs.sample()
        if persistent:
            x = slot_lattices.lattices[slot].clone().view(1, 1, *policy.spec_shape())
        else:
            index, x = lattices.sample(1, 0)
            x = x.unsqueeze(1)
        eps, ended = epsilon(step, d), False
        for _ in range(d.env_steps):
            scaled, before = scale_observation(spec.env.id, obs), x
            with torch.no_grad():
                x, q = run_env_step(policy.stacked(), x, torch.from_numpy(scaled).view(1, 1, -1), policy, fire)
            action = int(explore.integers(policy.n_actions)) if explore.random() < eps else int(q[0, 0].argmax())
            outcomes = every_outcome(envs, slot, policy.n_actions, spec) if all_actions else None
            next_obs, reward, terminated, truncated = envs.step(slot, action)
            reward = learning_reward(d, reward, terminated, next_obs)
            stored = before[0, 0].cpu().numpy() if persistent else None
            if history is not None:  # carried as (window start, (observations, count)) through the backups
                stored = history.window(slot, stored, scaled)
            for b in backups.push(slot, scaled, action, reward, scale_observation(spec.env.id, next_obs), terminated,
                                  truncated, stored, outcomes):
                lattice, window = b.lattice if history is not None else (b.lattice, None)
                memory.add(b.obs, b.action, b.reward, b.next_obs, b.done, lattice, b.outcomes, b.discount, window)
            if terminated or truncated:
                ended = True
                if history is not None:
                    history.end_episode(slot)
                break
            obs = next_obs
        if persistent:
            # the slot's next episode starts on a fresh lattice; the pool keeps the acting lattice
            follow = random_lattices(1, spec.nca, lattice_gen) if ended else x[:, 0]
            slot_lattices.put_back(torch.tensor([slot]), follow)
            index, _ = lattices.sample(1, 0)
        lattices.put_back(index, x[:, 0])
        return float(x.detach().abs().max())

    logged: list[tuple[int, dict[str, float]]] = []
    stateful = {"policy": policy, "target": target, "optimiser": optimiser, "lattices": lattices,
                "envs": envs, "memory": memory, "backups": backups, "explore": explore, "replay": replay,
                "eval": eval_rng, "fire": fire, "lattice_gen": lattice_gen}
    if persistent:
        stateful["slot_lattices"] = slot_lattices
    if history is not None:
        stateful["history"] = history
    saved = checkpoint.load() if checkpoint is not None else None
    first = 1
    if saved is not None:
        first, best, logged = resume(saved, stateful, result, policy)
        started -= saved["wall_s"]
        for logged_step, values in logged:
            log(logged_step, values)
    while memory.n_added < max(d.batch, d.learning_starts):  # counted, so a small memory cannot stall it
        act(0)
    for step in range(first, d.steps + 1):
        acting_absmax = act(step)
        drawn = memory.sample_index(d.batch, replay)
        batch = tuple(torch.from_numpy(a) for a in memory.take(drawn))
        outcomes = tuple(torch.from_numpy(a[drawn]) for a in memory.outcomes) if all_actions else None
        discount = torch.from_numpy(memory.discount[drawn]) if d.n_step > 1 else None
        stored = memory.lattice[drawn] if persistent else None
        if history is not None:
            stored = refresh_lattices(policy, torch.from_numpy(stored).to(device),
                                      torch.from_numpy(memory.history[drawn]).to(device),
                                      torch.from_numpy(memory.history_len[drawn]).to(device), fire)
        td_loss, q_mean = learn(policy, target, optimiser, lattices, batch, stored, spec, fire, step, outcomes, discount)
        values = {records.TRAIN_TD_LOSS: td_loss, records.TRAIN_EPSILON: epsilon(step, d),
                  records.TRAIN_Q_MEAN: q_mean}
        if d.lattice_regime != "pool":
            values[records.TRAIN_ACTING_ABSMAX] = acting_absmax
        if step % d.validate_every == 0 or step == d.steps:
            seeds, scores, lengths = validate(policy, policy.stacked(), spec, d.validate_episodes, eval_rng)
            score = float(scores.mean())
            result.curve_steps.append(step)
            result.curve_scores.append(score)
            result.evals.extend(EvalRow(step, e, int(s), float(v), int(n_))
                                for e, (s, v, n_) in enumerate(zip(seeds, scores, lengths, strict=True)))
            values[records.VALIDATION_SCORE] = score
            if score > best:
                best = score
                result.best_state = policy.snapshot()
        log(step, values)
        logged.append((step, values))
        progress(step, d.steps)
        if checkpoint is not None and step < d.steps and checkpoint.due():
            checkpoint.save(tensors_of({
                "step": step, "parts": capture(stateful), "best": best, "logged": logged,
                "curve_steps": result.curve_steps, "curve_scores": result.curve_scores,
                "evals": [tuple(row) for row in result.evals], "best_state": result.best_state,
                "resumed_from": result.resumed_from, "cpu": cpu_model(), "facts": checkpoint.facts,
                "wall_s": time.time() - started}))
    result.nonfinite_replaced = lattices.nonfinite_replaced + (slot_lattices.nonfinite_replaced if persistent else 0)
    values = {records.TRAIN_NONFINITE: float(result.nonfinite_replaced)}
    log(d.steps, values)
    result.state = policy.snapshot()
    result.wall_s = time.time() - started
    envs.close()
    return result
