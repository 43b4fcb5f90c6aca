"""Benchmark 3: one DDQN optimisation step, lattices folded into the batch vs a loop over them.

Subject: the learning part of ``ncactl.ddqn.train_ddqn`` as it is written there: the B sampled
transitions x N lattice configurations folded into one batch of B*N lattices (policy forward
with gradients, ``td_targets`` for policy + target as a population of two, loss, backward,
gradient clip, AdamW, Polyak, lattice put-back). Reference (written here): the same step with a
Python loop over the N lattice configurations, each a batch of B; the target is the mean over
the lattices of the per-lattice targets (eq. 8 is linear in that mean) and the loss is the
same sum over lattices of the mean squared TD error, so both compute the same gradients.

Candidates: the folded step with ``benchmarks.fast_nca`` patched in (its cells-last proposal is
now ncactl's own ``run_steps``, so this row is a control and should read ~1x); the
folded step with the Double-DQN target computed by two P = 1 passes (policy, then target)
instead of one population-of-two pass (:func:`td_targets_separate`; it draws the fire masks of
the two networks in two calls instead of one, so with fire_rate < 1 its random stream differs
from ncactl's); and both together.
Equality: with ``fire_rate = 1.0`` and the same lattices, loss and every gradient must agree.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor
from torch.profiler import record_function

from benchmarks import fast_nca
from benchmarks.harness import LoadMonitor, Result, interleaved
from ncactl.ddqn import polyak, td_targets
from ncactl.nca import NCA, LatticePool, bound_penalty, run_env_step
from ncactl.specs import RunSpec


def td_targets_separate(policy: NCA, target: NCA, after_s: Tensor, next_obs: Tensor, reward: Tensor,
                        done: Tensor, gamma: float, n_lattices: int, generator: torch.Generator) -> Tensor:
    """``ncactl.ddqn.td_targets`` with policy and target stepped one after the other (P = 1 each).

    A population of two runs its 3x3 perception as a grouped conv (groups=2) and its 1x1 layers
    as batched matmuls; two plain P = 1 passes use oneDNN's ungrouped kernels.
    """
    with torch.no_grad():
        _, q_policy = run_env_step({k: v.detach().unsqueeze(0) for k, v in policy.params.items()},
                                   after_s, next_obs, policy, generator)
        _, q_target = run_env_step({k: v.detach().unsqueeze(0) for k, v in target.params.items()},
                                   after_s, next_obs, policy, generator)
        greedy = q_policy[:, 0].argmax(dim=-1, keepdim=True)
        q_next = q_target[:, 0].gather(1, greedy).view(-1, n_lattices).mean(dim=1)
        return reward + (1.0 - done) * gamma * q_next


class Learner:
    """Policy, target, optimiser, lattice pool and a fixed transition batch for one spec."""

    def __init__(self, spec: RunSpec, seed: int = 0):
        d = spec.ddqn
        self.spec, self.d = spec, d
        generator = torch.Generator().manual_seed(seed)
        self.policy = NCA(spec.nca, 4, 2, generator)
        with torch.no_grad():
            for name, p in self.policy.params.items():
                if name.startswith(("update_", "readout_")):
                    p.copy_((torch.rand(p.shape, generator=generator) * 2 - 1) * 0.1)
        self.target = copy.deepcopy(self.policy)
        self.optimiser = torch.optim.AdamW(self.policy.parameters(), lr=d.lr, weight_decay=d.weight_decay)
        self.lattices = LatticePool(d.lattice_pool, spec.nca, torch.Generator().manual_seed(seed + 1))
        rng = np.random.default_rng(seed)
        b = d.batch
        self.obs = torch.from_numpy(rng.uniform(-1, 1, (b, 4)).astype(np.float32))
        self.next_obs = torch.from_numpy(rng.uniform(-1, 1, (b, 4)).astype(np.float32))
        self.action = torch.from_numpy(rng.integers(0, 2, b))
        self.reward = torch.ones(b)
        self.done = torch.from_numpy((rng.random(b) < 0.05).astype(np.float32))
        self.fire = torch.Generator().manual_seed(seed + 2)

    def sample(self) -> tuple[Tensor, Tensor]:
        return self.lattices.sample(self.d.batch * self.d.lattices, self.d.fresh_lattices)

    def folded_loss(self, x: Tensor, targets=td_targets) -> tuple[Tensor, Tensor]:
        """ncactl.ddqn's loss: x [B*N, C, H, W] (row b*N + i) -> (loss, lattices after s)."""
        d, n = self.d, self.d.lattices
        after_s, q = run_env_step(self.policy.stacked(), x.unsqueeze(1),
                                  self.obs.repeat_interleave(n, 0).unsqueeze(1), self.policy, self.fire)
        q_taken = q[:, 0].gather(1, self.action.repeat_interleave(n).unsqueeze(1)).view(d.batch, n)
        q_star = targets(self.policy, self.target, after_s.detach(),
                         self.next_obs.repeat_interleave(n, 0).unsqueeze(1), self.reward, self.done,
                         d.gamma, n, self.fire)
        td_loss = (q_taken - q_star.unsqueeze(1)).square().mean(dim=0).sum()
        return td_loss + bound_penalty(after_s, self.spec.nca), after_s[:, 0]

    def loop_loss(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The same loss with a Python loop over the N lattice configurations (batch B each)."""
        d, n = self.d, self.d.lattices
        afters, q_taken, q_stars = [], [], []
        for i in range(n):
            after_i, q_i = run_env_step(self.policy.stacked(), x[i::n].unsqueeze(1), self.obs.unsqueeze(1),
                                        self.policy, self.fire)
            q_taken.append(q_i[:, 0].gather(1, self.action.unsqueeze(1)).squeeze(1))
            q_stars.append(td_targets(self.policy, self.target, after_i.detach(), self.next_obs.unsqueeze(1),
                                      self.reward, self.done, d.gamma, 1, self.fire))
            afters.append(after_i)
        q_star = torch.stack(q_stars).mean(dim=0)
        td_loss = sum((qt - q_star).square().mean() for qt in q_taken)
        bound = sum(bound_penalty(a, self.spec.nca) for a in afters) / n
        after_s = torch.stack([a[:, 0] for a in afters], dim=1).flatten(0, 1)  # back to row b*N + i
        return td_loss + bound, after_s

    def separate_loss(self, x: Tensor) -> tuple[Tensor, Tensor]:
        return self.folded_loss(x, td_targets_separate)

    def step(self, loss_fn: Callable[[Tensor], tuple[Tensor, Tensor]]) -> float:
        """One optimisation step as train_ddqn takes it (the acting half is not timed here)."""
        index, x = self.sample()
        loss, after_s = loss_fn(x)
        self.optimiser.zero_grad()
        loss.backward()
        with record_function("bench::optimiser"):
            torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.d.grad_clip)
            self.optimiser.step()
            polyak(self.target, self.policy, self.d.tau)
        self.lattices.put_back(index, after_s)
        return float(loss.detach())


def gradients(learner: Learner, loss_fn, x: Tensor) -> tuple[float, dict[str, Tensor]]:
    loss, _ = loss_fn(x)
    names = list(learner.policy.params)
    grads = torch.autograd.grad(loss, [learner.policy.params[k] for k in names])
    return float(loss.detach()), dict(zip(names, grads, strict=True))


def equality(spec: RunSpec) -> dict:
    """Loss and gradients of loop and fast-path against the folded step, fire_rate 1.0."""
    spec = spec.model_copy(update={"nca": spec.nca.model_copy(update={"fire_rate": 1.0})})
    learner = Learner(spec)
    _, x = learner.sample()
    ref_loss, ref = gradients(learner, learner.folded_loss, x)
    out = {}
    for name, fn in (("loop", learner.loop_loss), ("fast_nca", learner.folded_loss),
                     ("separate_targets", learner.separate_loss)):
        if name == "fast_nca":
            with fast_nca.patched():
                loss, grads = gradients(learner, fn, x)
        else:
            loss, grads = gradients(learner, fn, x)
        rel = max(float((grads[k] - ref[k]).abs().max()) / max(float(ref[k].abs().max()), 1e-30) for k in ref)
        out[name] = {"loss_rel_diff": abs(loss - ref_loss) / max(abs(ref_loss), 1e-30), "grad_max_rel_diff": rel}
    return out


def profile_step(spec: RunSpec, steps: int = 3) -> dict[str, float]:
    """Where one folded optimisation step spends its time, by top-level profiler ranges (self+children).

    Categories: conv forward (conv2d calls, policy and target), conv backward (autograd
    ConvolutionBackward nodes), other backward nodes, optimiser (AdamW, clip, Polyak), and
    other forward work (clamp, fire masks, pre/post-process, indexing, pool).
    """
    from torch.profiler import ProfilerActivity, profile

    learner = Learner(spec)
    learner.step(learner.folded_loss)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            with record_function("bench::step"):
                learner.step(learner.folded_loss)
    totals: dict[str, float] = {}

    def add(key: str, us: float) -> None:
        totals[key] = totals.get(key, 0.0) + us

    def walk(event) -> None:
        name = event.name
        if name.startswith("autograd::engine::evaluate_function: "):
            node = name.split(": ", 1)[1]
            add("conv backward" if node.startswith(("ConvolutionBackward", "MkldnnConvolutionBackward"))
                else "other backward", event.cpu_time_total)
            return
        if name in ("aten::conv2d", "aten::convolution"):
            add("conv forward", event.cpu_time_total)
            return
        if name == "bench::optimiser":
            add("optimiser (AdamW, clip, Polyak)", event.cpu_time_total)
            return
        children = event.cpu_children
        if not children:
            add("other forward (elementwise, rng, indexing, pool)", event.self_cpu_time_total)
            return
        add("other forward (elementwise, rng, indexing, pool)", event.self_cpu_time_total)
        for child in children:
            walk(child)

    for event in prof.events():
        if event.name == "bench::step":
            walk_children = event.cpu_children
            add("other forward (elementwise, rng, indexing, pool)", event.self_cpu_time_total)
            for child in walk_children:
                walk(child)
    total = sum(totals.values())
    top = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15)
    return {"fractions": {k: v / total for k, v in sorted(totals.items(), key=lambda kv: -kv[1])},
            "step_ms_under_profiler": total / steps / 1e3, "top_ops": top}


def run(spec: RunSpec, *, reps: int = 5, with_profile: bool = True) -> tuple[list[Result], dict]:
    learners = {name: Learner(spec) for name in ("folded", "loop", "fast", "separate", "separate_fast")}

    def folded():
        learners["folded"].step(learners["folded"].folded_loss)

    def loop():
        learners["loop"].step(learners["loop"].loop_loss)

    def fast():
        with fast_nca.patched():
            learners["fast"].step(learners["fast"].folded_loss)

    def separate():
        learners["separate"].step(learners["separate"].separate_loss)

    def separate_fast():
        with fast_nca.patched():
            learners["separate_fast"].step(learners["separate_fast"].separate_loss)

    checks = equality(spec)
    with LoadMonitor() as load:
        timings = interleaved({"folded": folded, "loop": loop, "fast": fast, "separate": separate,
                               "separate_fast": separate_fast}, reps=reps, chunk_s=0.3, warmup=1)
    d = spec.ddqn
    shape = f"B={d.batch} transitions x N={d.lattices} lattices, {spec.nca.height}x{spec.nca.width}x{spec.nca.channels}, {spec.nca.steps} NCA steps"
    info = {"equality": checks, "other_cores_busy": load.other_cores, "shape": shape,
            "seconds": {k: v.median for k, v in timings.items()}, "wall_seconds": {k: v.wall for k, v in timings.items()}}
    if with_profile:
        info["profile"] = profile_step(spec)
    ref = timings["loop"].median
    return [
        Result("ddqn_step_folded_vs_loop", timings["folded"].median, "s", ref, ratio=ref / timings["folded"].median,
               goal=3.0, note=f"{shape}; grad rel diff loop vs folded {checks['loop']['grad_max_rel_diff']:.1e}"),
        Result("ddqn_step_fast_nca_vs_loop", timings["fast"].median, "s", ref, ratio=ref / timings["fast"].median,
               goal=3.0, note=f"candidate: folded + cells-last lattices; grad rel diff {checks['fast_nca']['grad_max_rel_diff']:.1e}"),
        Result("ddqn_step_fast_nca_vs_folded", timings["fast"].median, "s", timings["folded"].median,
               ratio=timings["folded"].median / timings["fast"].median, note="candidate speed-up over ncactl as is"),
        Result("ddqn_step_separate_targets_vs_folded", timings["separate"].median, "s", timings["folded"].median,
               ratio=timings["folded"].median / timings["separate"].median,
               note=f"candidate: td_targets as two P=1 passes; grad rel diff "
                    f"{checks['separate_targets']['grad_max_rel_diff']:.1e}"),
        Result("ddqn_step_separate_targets_fast_nca_vs_folded", timings["separate_fast"].median, "s",
               timings["folded"].median, ratio=timings["folded"].median / timings["separate_fast"].median,
               note="candidate: both"),
        Result("ddqn_step_best_candidate_vs_loop", min(timings[k].median for k in ("fast", "separate", "separate_fast")),
               "s", ref, ratio=ref / min(timings[k].median for k in ("fast", "separate", "separate_fast")), goal=3.0,
               note="fastest exact candidate against the loop reference"),
    ], info
