"""Benchmark 3: one DDQN learning step at the experiments' defaults, ncactl's against CODE_VERSION 0.2.0's.

Subject: ``ncactl.ddqn.learn`` as ``train_ddqn`` calls it: the B sampled transitions x N lattice
configurations folded into one batch of B*N lattices (policy forward with gradients,
``td_targets`` for policy + target as a population of two, loss, backward, clip, AdamW, Polyak,
lattice put-back). Reference: :func:`benchmarks.v020.learning_step`, the frozen copy of the step
0.2.0 ran. Both start from the same weights, lattice pool, fire stream and transition batch, so
they must hold the same weights after every step: ``equal`` checks two steps bit for bit.

Second row (both ncactl): the folded step against a Python loop over the N configurations, each a
batch of B (eq. 8 is linear in the mean over lattices, so both compute the same gradients).

Measured and not adopted (see the issue 26 commits): ``torch.compile`` of ``update_delta`` (80 s to
compile on this machine, then 1.35x slower than eager), policy and target as two P = 1 passes
(0.93-0.96x), and fired-cells-only perception by gather + matmul (1.03x: the gathers and their
scatter-add backward cost what the skipped FLOPs saved; not exact).
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import Tensor

from benchmarks import v020
from benchmarks.harness import LoadMonitor, Result, interleaved
from ncactl import ddqn
from ncactl.nca import NCA, bound_penalty, core_widths, run_env_step
from ncactl.pool import LatticePool
from ncactl.specs import RunSpec


class Learner:
    """Policy, target, optimiser, lattice pool, fire stream and a fixed transition batch for one spec."""

    def __init__(self, spec: RunSpec, seed: int = 0, n_obs: int = 4, n_actions: int = 2):
        d = spec.ddqn
        self.spec, self.d = spec, d
        generator = torch.Generator().manual_seed(seed)
        self.policy = NCA(spec.nca, n_obs, n_actions, generator)
        with torch.no_grad():
            for p in self.policy.params.values():  # generic weights: the zero update layer would stop gradients
                p.add_(0.1 * torch.randn(p.shape, generator=generator))
        self.target = copy.deepcopy(self.policy)
        self.optimiser = torch.optim.AdamW(self.policy.parameters(), lr=d.lr, weight_decay=d.weight_decay)
        self.lattices = LatticePool(d.lattice_pool, spec.nca, torch.Generator().manual_seed(seed + 1))
        rng = np.random.default_rng(seed)
        b = d.batch
        self.batch = (torch.from_numpy(rng.uniform(-1, 1, (b, n_obs)).astype(np.float32)),
                      torch.from_numpy(rng.integers(0, n_actions, b)), torch.ones(b),
                      torch.from_numpy(rng.uniform(-1, 1, (b, n_obs)).astype(np.float32)),
                      torch.from_numpy((rng.random(b) < 0.05).astype(np.float32)))
        self.fire = torch.Generator().manual_seed(seed + 2)

    def ncactl_step(self) -> float:
        return ddqn.learn(self.policy, self.target, self.optimiser, self.lattices, self.batch, None, self.spec,
                          self.fire, 1)[0]

    def v020_step(self) -> float:
        return v020.learning_step(self.policy, self.target, self.optimiser, self.lattices, self.batch, self.d,
                                  self.spec, self.fire)

    def loop_step(self) -> float:
        """The learning step with a Python loop over the N lattice configurations (batch B each)."""
        d, n = self.d, self.d.lattices
        obs, action, reward, next_obs, done = self.batch
        index, x = self.lattices.sample(d.batch * n, d.fresh_lattices)
        afters, q_taken, q_stars = [], [], []
        for i in range(n):
            after_i, q_i = run_env_step(self.policy.stacked(), x[i::n].unsqueeze(1), obs.unsqueeze(1), self.policy,
                                        self.fire)
            q_taken.append(q_i[:, 0].gather(1, action.unsqueeze(1)).squeeze(1))
            q_stars.append(ddqn.td_targets(self.policy, self.target, x[i::n].unsqueeze(1), next_obs.unsqueeze(1),
                                           reward, done, d.gamma, 1, self.fire))
            afters.append(after_i)
        q_star = torch.stack(q_stars).mean(dim=0)
        td_loss = sum((qt - q_star).square().mean() for qt in q_taken)
        loss = td_loss + sum(bound_penalty(a, self.spec.nca) for a in afters) / n
        self.optimiser.zero_grad()
        loss.backward()
        ddqn.condition_gradients(self.policy.parameters(), d)
        self.optimiser.step()
        ddqn.polyak(self.target, self.policy, d.tau)
        self.lattices.put_back(index, torch.stack([a[:, 0] for a in afters], dim=1).flatten(0, 1))
        return float(td_loss.detach())

    def weights(self) -> dict[str, Tensor]:
        return self.policy.snapshot()


def equality(spec: RunSpec, steps: int = 2) -> dict:
    """ncactl's step against 0.2.0's from the same state: TD losses and weights after ``steps`` steps."""
    ours, frozen = Learner(spec), Learner(spec)
    losses = [(ours.ncactl_step(), frozen.v020_step()) for _ in range(steps)]
    a, b = ours.weights(), frozen.weights()
    worst = max(float((a[k] - b[k]).abs().max()) for k in a)
    return {"steps": steps, "losses_equal": all(x == y for x, y in losses),
            "weights_equal": all(torch.equal(a[k], b[k]) for k in a), "weights_max_abs_diff": worst}


def step_flops(spec: RunSpec) -> float:
    """FLOPs of one learning step from the layer shapes (2 * in * out per cell and layer).

    Policy forward, its backward (input and weight gradients: 2x), and the target pass of two
    networks; the post-process and the pre-process are left out (under 1% of the cells' work).
    """
    s = spec.nca
    perception, hidden = core_widths(s, 4)
    written = s.channels - 1 if s.post_process else s.channels
    per_cell = 2 * (9 * s.channels * perception + perception * hidden + hidden * written)
    cells = spec.ddqn.batch * spec.ddqn.lattices * s.height * s.width * (s.steps - 1)
    return cells * per_cell * (1 + 2 + 2)


def profile_step(spec: RunSpec, steps: int = 2) -> dict:
    """Where ncactl's learning step spends its time, by operator (self CPU time, summed)."""
    from torch.profiler import ProfilerActivity, profile

    learner = Learner(spec)
    learner.ncactl_step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            learner.ncactl_step()
    groups = {"3x3 conv forward (oneDNN)": ("aten::mkldnn_convolution",),
              "conv backward (3x3; 1x1 weight gradients)": ("aten::convolution_backward",),
              "per-cell matmuls (1x1 forward, input gradients)": ("aten::addmm", "aten::mm", "aten::baddbmm"),
              "fire-mask RNG": ("aten::uniform_",)}
    totals = dict.fromkeys([*groups, "elementwise, copies, indexing, optimiser"], 0.0)
    for event in prof.key_averages():
        key = next((g for g, names in groups.items() if event.key in names), "elementwise, copies, indexing, optimiser")
        totals[key] += event.self_cpu_time_total
    total = sum(totals.values())
    top = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12)
    return {"fractions": {k: v / total for k, v in sorted(totals.items(), key=lambda kv: -kv[1])},
            "step_ms_under_profiler": total / steps / 1e3, "top_ops": top}


def run(spec: RunSpec, *, reps: int = 5, with_profile: bool = True, peak_gflops: float | None = None
        ) -> tuple[list[Result], dict]:
    learners = {name: Learner(spec) for name in ("ncactl", "v020", "loop")}
    checks = equality(spec)
    with LoadMonitor() as load:
        timings = interleaved({"ncactl": learners["ncactl"].ncactl_step, "v020": learners["v020"].v020_step,
                               "loop": learners["loop"].loop_step}, reps=reps, chunk_s=0.0, warmup=1)
    d, s = spec.ddqn, spec.nca
    shape = (f"B={d.batch} transitions x N={d.lattices} lattices, {s.height}x{s.width}x{s.channels}, "
             f"{s.steps} NCA steps, fire rate {s.fire_rate}")
    flops = step_flops(spec)
    ours, frozen, loop = (timings[k].median for k in ("ncactl", "v020", "loop"))
    info = {"equality": checks, "other_cores_busy": load.other_cores, "shape": shape, "step_gflop": flops / 1e9,
            "seconds": {k: v.median for k, v in timings.items()}, "spread": {k: v.spread for k, v in timings.items()},
            "wall_seconds": {k: v.wall for k, v in timings.items()}}
    if with_profile:
        info["profile"] = profile_step(spec)
    exact = "bit-identical" if checks["weights_equal"] and checks["losses_equal"] else \
        f"NOT bit-identical (weights max |diff| {checks['weights_max_abs_diff']:.1e})"
    rows = [
        Result("ddqn_step_vs_v020", ours, "s", frozen, ratio=frozen / ours, goal=2.0,
               note=f"{shape}; ncactl.ddqn.learn vs the frozen 0.2.0 step (benchmarks/v020.py): {exact} after "
                    f"{checks['steps']} steps", extra={"exact": checks["weights_equal"]}),
        Result("ddqn_step_folded_vs_loop", ours, "s", loop, ratio=loop / ours, goal=3.0,
               note=f"{shape}; the N lattice configurations folded into the batch vs a loop over them"),
    ]
    if peak_gflops:
        gflops = flops / ours / 1e9
        rows.append(Result("ddqn_step_peak_fraction", gflops, "GFLOP/s", peak_gflops,
                           note=f"{flops / 1e9:.1f} GFLOP per step by layer shapes over the matmul peak of this run"))
    return rows, info
