"""Experiment specs: pydantic models, experiments.yaml loading, variants and scales.

Config is data, validated once at the edge. ``experiments.yaml`` holds ``defaults``
(a partial :class:`RunSpec`), named ``variants`` (partial overrides), ``experiments`` (which
variants, plus their own overrides) and ``scales`` (overrides applied last). Resolution order:
defaults <- experiment overrides <- variant overrides <- scale overrides (the scale's
``per_env`` block last of all). Every experiment x variant x scale is resolved and validated when
the file is loaded, so a bad value anywhere is reported at once, with its path.
"""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ncactl.env_facts import CARTPOLE, DEFAULT_MAX_STEPS, ENV_INFO
from ncactl.layout import io_layout


class SpecError(ValueError):
    """A spec file or value is invalid; the message names the field or path."""


ADDED = {"added": True}
"""``Field(json_schema_extra=ADDED)`` marks a field added after runs were stored: while it holds its
default it is left out of content hashes (:meth:`Spec.hash_payload`), so those runs keep their ids."""


class Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    def hash_payload(self, **dump_options: Any) -> dict:
        """``model_dump(mode="json")`` without the added fields that hold their defaults."""
        return _drop_added_defaults(self, self.model_dump(mode="json", **dump_options))


def _drop_added_defaults(model: Spec, payload: dict) -> dict:
    for name, field in type(model).model_fields.items():
        if name not in payload:
            continue
        value = getattr(model, name)
        extra = field.json_schema_extra
        if isinstance(extra, dict) and extra.get("added"):
            if value == field.get_default(call_default_factory=True):
                del payload[name]
        elif isinstance(value, Spec):
            _drop_added_defaults(value, payload[name])
    return payload


class EnvSpec(Spec):
    id: Literal[tuple(ENV_INFO)] = Field(  # the supported ids, written once in env_facts
        CARTPOLE, description="gymnasium environment id (ContextualBandit-v0: ncactl's one-step sanity "
                                   "task, reward 1 for action [obs_0 > 0])")
    max_steps: int = Field(DEFAULT_MAX_STEPS, ge=1, description="episode step cap (the paper: 2000)")


class NCASpec(Spec):
    network: Literal["nca", "mlp"] = Field(
        "nca", json_schema_extra=ADDED,
        description="the Q-network / controller: the NCA, or an MLP control (ours: observation -> mlp_width -> "
                    "mlp_width -> actions, ReLU, no lattice) that shows what the training loop can do")
    mlp_width: int = Field(64, ge=1, json_schema_extra=ADDED,
                           description="hidden width of both layers of the mlp network")
    height: int = Field(8, ge=3, le=1024, description="lattice rows H")
    width: int = Field(8, ge=3, le=1024, description="lattice columns W")
    channels: int = Field(12, ge=3, le=1024, description="channels C; the last one is the output channel")
    perception: Literal["learned", "sobel"] = Field(
        "learned", description="3x3 perception: learned conv (Variengien) or fixed identity+Sobel+Laplacian")
    perception_width: int = Field(32, ge=1, description="output width of the learned 3x3 perception")
    hidden_width: int = Field(32, ge=1, description="width of the per-cell hidden layer of f")
    pre_process: bool = Field(True, description="new architecture: observation MLP into channels 0..C-2")
    post_process: bool = Field(True, description="new architecture: channel-attention readout of the last channel")
    pre_process_width: int = Field(16, ge=1, description="hidden width of the pre-process MLP")
    attention_reduction: int = Field(2, ge=1, description="squeeze ratio r of the channel attention")
    match_parameters: bool = Field(
        True, description="widen the core when a part is off so all variants stay within ~15% in size")
    input_repeat: int = Field(1, ge=1, description="input cells per observation dimension")
    fire_rate: float = Field(0.5, gt=0.0, le=1.0, description="Bernoulli rate of the per-cell fire mask")
    steps: int = Field(24, ge=2, description="NCA steps per environment step / pre-training step (N)")
    boundary: Literal["zero", "circular"] = Field("zero", description="lattice boundary")
    init_range: float = Field(0.1, gt=0.0, description="fresh lattices are U[-init_range, init_range]")
    bound: float = Field(5.0, gt=0.0, description="bound of the lattice values for the penalty")
    bound_weight: float = Field(100.0, ge=0.0, description="weight of the mean squared overflow (Variengien: 100)")
    q_scale: float = Field(
        10.0, gt=0.0,
        description="Q = q_scale * last channel (Variengien: 100); keeps Q of ~20 inside the bound")
    q_readout: Literal["direct", "dueling"] = Field(
        "direct", json_schema_extra=ADDED,
        description="how the output cells o_a become Q (ours): direct = q_scale * o_a (CODE_VERSION 0.2.0); "
                    "dueling = q_scale * mean_a(o) + advantage_scale * (o_a - mean_a(o)), a value and an "
                    "advantage read at separate gains, so an action gap ~1% of Q needs no 1% precision in a cell")
    advantage_scale: float = Field(
        5.0, gt=0.0, json_schema_extra=ADDED,
        description="gain of the advantage o_a - mean_a(o) under q_readout dueling")


class PretrainSpec(Spec):
    method: Literal["none", "standard", "implicit", "explicit", "explicit-target"] = Field(
        "implicit", description="docs/method.md section 3; none: no pre-training (a fresh network, e.g. the mlp control); "
                                "explicit-target (ours): explicit's driven record, its C(r) matched to exp(-r / xi*), "
                                "xi* = xi_target_fraction x L")
    steps: int = Field(1000, ge=0, description="pre-training optimisation steps")
    batch: int = Field(32, ge=1, description="lattices per step")
    pool_size: int = Field(256, ge=1, description="lattice pool size P")
    fresh_per_batch: int = Field(4, ge=1, description="fresh random lattices per batch (at least one)")
    lr: float = Field(1e-3, gt=0.0, description="Adam learning rate")
    target_scale: float = Field(1.0, gt=0.0, description="target = target_scale * mean of the inputs")
    corr_steps: int = Field(32, ge=4, description="explicit: recorded NCA steps T_corr for C(r)")
    corr_warmup: int = Field(16, ge=0, description="explicit: transient NCA steps discarded before recording")
    input_period: int = Field(8, ge=1, description="explicit: inputs are redrawn every this many NCA steps")
    remove_spatial_mean: bool = Field(True, description="remove the per-frame spatial mean before C(r)")
    fit_max: float = Field(3.0, ge=1.0, description="largest r of the exponential fit (L/4..L/2 on small lattices)")
    explicit_fit: Literal["anchored", "free"] = Field(
        "anchored", description="explicit loss: fit C(r) = exp(-r/xi) through C(0) = 1 (docs/method.md's form; default) "
                                "or with a free amplitude (the reference estimator, which a rising C(r) games)")
    explicit_task_weight: float = Field(
        0.0, ge=0.0, json_schema_extra=ADDED,
        description="explicit: weight of the implicit mean-of-inputs MSE added to 1/xi (ours; 0: the thesis's loss). "
                    "> 0 also trains the post-process: maximising xi alone shuts the inputs out (reach R^2 0.019)")
    xi_target_fraction: float = Field(
        0.35, gt=0.0, le=1.0, json_schema_extra=ADDED,
        description="explicit-target: xi* of the target profile exp(-r / xi*) the loss matches C(r) to, as a fraction "
                    "of min(H, W) (ours; inside the success test's window, where 1/xi drives xi to the fit's cap)")
    xi_floor: float = Field(0.01, gt=0.0, lt=1.0, description="C(r) below this is noise and left out of the fit")
    xi_every: int = Field(25, ge=1, description="log xi every this many steps (xi needs its own rollout)")
    xi_success: float = Field(1.5, gt=0.0, description="success test: the final xi must exceed this (the xi floor)")
    xi_max_fraction: float = Field(
        0.5, gt=0.0, json_schema_extra=ADDED,
        description="success test: the final xi must be at most this x min(H, W) (about L/2: a larger xi is a flat C(r))")
    success_min_decay: float = Field(
        0.1, json_schema_extra=ADDED,
        description="success test: C(1) - C(min(H, W) // 2) must reach this (a flat, zero or rising C(r) fails)")
    success_min_variance: float = Field(
        1e-4, ge=0.0, json_schema_extra=ADDED,
        description="success test: the median over sites of the temporal variance of the driven information "
                    "channels must exceed this (a dead or frozen lattice fails)")
    success_min_reach: float = Field(
        0.5, le=1.0, json_schema_extra=ADDED,
        description="success test: the input reach R^2 (median over output features, ncactl.reach) must exceed "
                    "this (outputs blind to the observation fail)")
    start: Literal["fresh", "implicit"] = Field(
        "fresh", json_schema_extra=ADDED,
        description="explicit methods: start from a fresh NCA (the thesis) or from the seed's implicit pre-training "
                    "(ours; its cache entry, `start_steps` steps): the explicit loss then reshapes C(r) of an NCA whose "
                    "outputs already see the input, which a fresh start never reached (docs/method.md section 3)")
    start_steps: int = Field(
        3000, ge=1, json_schema_extra=ADDED,
        description="start implicit: the implicit stage's steps (3000, the implicit variant's, so the two share it)")
    gate_methods: tuple[Literal["standard", "implicit", "explicit", "explicit-target"], ...] = Field(
        ("explicit", "explicit-target"), json_schema_extra=ADDED,
        description="methods whose runs are success-gated: up to `attempts` pre-trainings, control training "
                    "from the first that passes, failed run when none does; other methods run one attempt, ungated")
    attempts: int = Field(
        3, ge=1, json_schema_extra=ADDED,
        description="success gating: pre-training attempts M per seed of a gated method (sub-seeds from the run seed)")

    @property
    def explicit(self) -> bool:
        """Whether the method trains on the driven record's correlation (explicit or explicit-target)."""
        return self.method in ("explicit", "explicit-target")

    def start_stage(self) -> "PretrainSpec":
        """With ``start: implicit``, the implicit pre-training this one starts from: the same spec with
        method implicit, ``start_steps`` steps and no explicit task (the implicit variant's, where the
        explicit-only fields keep their defaults)."""
        return self.model_copy(update=dict(method="implicit", start="fresh", steps=self.start_steps,
                                           start_steps=type(self).model_fields["start_steps"].default,
                                           explicit_task_weight=0.0))

    @property
    def gated(self) -> bool:
        """Whether runs of this pre-training are success-gated (``method`` in ``gate_methods``)."""
        return self.method in self.gate_methods

    @model_validator(mode="after")
    def _fresh_fits(self) -> "PretrainSpec":
        if self.fresh_per_batch > self.batch:
            raise ValueError("fresh_per_batch must not exceed batch")
        if self.batch > self.pool_size:
            raise ValueError("batch must not exceed pool_size")
        if self.explicit_task_weight > 0 and not self.explicit:
            raise ValueError("explicit_task_weight applies to the explicit methods only")
        if self.start != "fresh" and not self.explicit:
            raise ValueError("start applies to the explicit methods only")
        return self


READOUT_FIELDS = ("q_scale", "q_readout", "advantage_scale")
"""NCASpec fields of how Q is read from the output cells: control training uses them, pre-training
never does, so the pre-training cache key leaves them out."""


GATE_FIELDS = ("xi_max_fraction", "success_min_decay", "success_min_variance", "success_min_reach",
               "gate_methods", "attempts")
"""PretrainSpec fields of the success test and the gating: they never change pre-trained weights,
so the pre-training cache key leaves them out (``xi_success`` predates them and stays in it)."""


class DDQNSpec(Spec):
    steps: int = Field(3500, ge=1, description="optimisation steps (paper: 3500 on CartPole, x3 on LunarLander)")
    batch: int = Field(32, ge=1, description="transitions per optimisation step")
    lattices: int = Field(2, ge=1, description="lattice configurations N per transition, folded into the batch")
    gamma: float = Field(0.95, gt=0.0, le=1.0, description="discount")
    tau: float = Field(0.1, gt=0.0, le=1.0, description="Polyak rate of the target network (paper: 0.1)")
    lr: float = Field(1e-3, gt=0.0, description="AdamW learning rate (paper: 1e-3, no annealing)")
    weight_decay: float = Field(0.01, ge=0.0, description="AdamW weight decay (torch default)")
    grad_clip: float = Field(10.0, gt=0.0, description="gradient norm clip; keeps early TD errors bounded")
    grad_norm: Literal["clip", "per_tensor"] = Field(
        "clip", description="clip: global norm clip at grad_clip; per_tensor: Variengien's g / (|g| + 1e-8) per tensor")
    next_lattice: Literal["same", "after"] = Field(
        "same", description="lattices that evaluate s' in eq. 8: same (docs/method.md, the paper's listing: the L_i "
                            "that evaluated s) or after (the L_i after processing s: the recurrent Bellman backup)")
    lattice_regime: Literal["pool", "acting", "persistent"] = Field(
        "acting",
        description="which lattices act and learn (docs/method.md section 4): acting = only the acting lattices are "
                    "written back to the pool (the method and the thesis's listing; default from CODE_VERSION 0.4.0); "
                    "pool = the learning lattices are written back too (CODE_VERSION 0.2.0-0.3.0); persistent = each environment-pool slot "
                    "keeps one lattice through its episode, stored with every transition, and learning evaluates "
                    "Q(s, a, L_s) on that lattice plus lattices - 1 pool configurations (the pool holds acting lattices)")
    learning_starts: int = Field(
        0, ge=0, json_schema_extra=ADDED,
        description="transitions collected (at epsilon eps_start) before the first optimisation step; "
                    "at least batch (0: batch, CODE_VERSION 0.2.0)")
    reward: Literal["env", "failure", "failure-centred"] = Field(
        "env", json_schema_extra=ADDED,
        description="the reward learning sees (ours; validation always scores the environment's): env = the "
                    "environment's (CODE_VERSION 0.2.0); failure = -1 on a terminating step and 0 otherwise, "
                    "CartPole's survival task with Q = 0 for a state that never fails; failure-centred = failure "
                    "plus -(1 - gamma) sin^2(pi x / 4.8) on every other step (Variengien's cos^2 position reward, "
                    "shifted and scaled so that Q stays in [-1, 0]) (both CartPole-v1 only)")
    target_clip: tuple[float, float] | None = Field(
        None, json_schema_extra=ADDED,
        description="(low, high): clamp every TD target Q* to the value range the reward allows (ours; none: "
                    "unclamped, CODE_VERSION 0.3.0). Under reward failure Q lies in [-1, 0], and bootstrapping "
                    "alone let the mean Q drift to +0.4..0.9 (docs/training-loop.md)")
    advantage_learning: float = Field(
        0.0, ge=0.0, lt=1.0, json_schema_extra=ADDED,
        description="alpha of the advantage-learning target (ours; Baird 1999, Bellemare et al. 2016; 0: eq. 8 as "
                    "the thesis): Q* - alpha * (max_b Q(s, b, L_i) - Q(s, a, L_i)) with the policy's own detached Q on "
                    "each lattice, which widens the action gap about 1 / (1 - alpha)-fold; the NCA does not resolve a "
                    "gap of 0.5-1% of Q under MSE (docs/training-loop.md)")
    backup: Literal["taken", "all-actions"] = Field(
        "taken", json_schema_extra=ADDED,
        description="which actions' Q a transition trains (ours for all-actions): taken = the taken action's, eq. 8 "
                    "(the thesis); all-actions = every action's, each with its own target from the settable "
                    "simulator's step from s (CartPole only), so the loss sees the action gap directly")
    gap_weight: float = Field(
        1.0, ge=0.0, json_schema_extra=ADDED,
        description="with backup all-actions: the loss is (mean_a Q - mean_a Q*)^2 + gap_weight * mean_a of the "
                    "squared error of Q_a - mean Q against Q*_a - mean Q* (1: the MSE over all actions). In "
                    "distillation the NCA learned the policy only with the gap weighted (docs/training-loop.md)")
    n_step: int = Field(
        1, ge=1, json_schema_extra=ADDED,
        description="steps per backup (ours; 1: eq. 8, the thesis): the target is the discounted sum of n rewards "
                    "plus gamma^n Q(s_{t+n}), shorter where the episode ended (ncactl/nstep.py), so a failure "
                    "reaches the actions n steps before it in one backup")
    burn_in: int = Field(
        0, ge=0, json_schema_extra=ADDED,
        description="with lattice_regime persistent (ours; R2D2's burn-in; 0: none): each transition stores the lattice "
                    "from burn_in steps earlier in its episode (its fresh start, if nearer) and the observations since, "
                    "and learning re-runs them through the current weights first, so a replayed lattice is the one "
                    "today's controller would have built, not the one the weights of its time built (ncactl/burn_in.py)")
    td_loss: Literal["mse", "huber"] = Field("mse", description="TD loss: mse (paper) or huber (smooth L1, delta 1)")
    td_units: Literal["q", "cell"] = Field(
        "q", json_schema_extra=ADDED,
        description="the units the TD loss is measured in (ours): q = Q itself (CODE_VERSION 0.4.0); cell = the NCA's "
                    "output cell, Q / nca.q_scale against Q* / nca.q_scale, as Variengien fits his targets x 0.01. At "
                    "q_scale s the MSE in q units is s^2 times the cell one, so the bound penalty is s^2 times weaker "
                    "against it (LunarLander at 50: 2500x, and the lattice grew past its bound until Q diverged); "
                    "huber's delta and grad_clip act in the chosen units. The same at q_scale 1; for the mlp, whose Q "
                    "is its output, and for ES runs it does nothing and is left out of run ids (docs/method.md section 4)")
    env_pool: int = Field(10, ge=1, description="environment pool size")
    env_steps: int = Field(2, ge=1, description="K: env steps from a pooled state per optimisation step")
    lattice_pool: int = Field(512, ge=1, description="lattice pool size")
    fresh_lattices: int = Field(1, ge=0, description="fresh random lattices per learning batch")
    early_memory: int = Field(1000, ge=1, description="size of the early memory (first transitions)")
    early_fraction: float = Field(0.25, ge=0.0, le=1.0, description="share of each batch drawn from the early memory")
    memory: int = Field(50000, ge=1, description="main replay memory capacity")
    eps_start: float = Field(1.0, ge=0.0, le=1.0, description="epsilon at step 0")
    eps_end: float = Field(0.05, ge=0.0, le=1.0, description="epsilon after eps_steps (linear schedule)")
    eps_steps: int = Field(1500, ge=1, description="length of the linear epsilon schedule")
    validate_every: int = Field(50, ge=1, description="validation every V optimisation steps")
    validate_episodes: int = Field(3, ge=1, description="episodes per validation point (one jumps by +-100)")

    @model_validator(mode="after")
    def _pool_fits(self) -> "DDQNSpec":
        if self.batch * self.lattices > self.lattice_pool:
            raise ValueError("batch * lattices must not exceed lattice_pool")
        if self.fresh_lattices > self.batch * self.lattices:
            raise ValueError("fresh_lattices must not exceed batch * lattices")
        if self.target_clip is not None and not self.target_clip[0] < self.target_clip[1]:
            raise ValueError("target_clip must be (low, high) with low < high")
        if self.backup == "taken" and self.gap_weight != 1.0:
            raise ValueError("gap_weight needs backup: all-actions")
        if self.backup == "all-actions" and (self.advantage_learning or self.td_loss != "mse"):
            raise ValueError("backup all-actions takes neither advantage_learning nor td_loss huber")
        if self.n_step > 1 and (self.backup != "taken" or self.next_lattice != "same"):
            raise ValueError("n_step > 1 needs backup: taken and next_lattice: same (the lattice after s is not "
                             "the one before s_{t+n})")
        if self.burn_in and self.lattice_regime != "persistent":
            raise ValueError("burn_in needs lattice_regime: persistent (only there is a lattice stored with each transition)")
        return self


class ESSpec(Spec):
    generations: int = Field(50, ge=1, description="generations (paper: 50 on CartPole, x3 on LunarLander)")
    mu: int = Field(20, ge=2, description="parents kept by truncation selection; mu children per generation")
    sigma0: float = Field(0.2, gt=0.0, description="initial per-tensor mutation sigma")
    p0: float = Field(0.05, ge=0.0, le=1.0, description="initial per-tensor mutation probability (paper)")
    tensor_fraction: float = Field(0.1, gt=0.0, le=1.0, description="share of tensors mutated per child (paper: 10%)")
    rule: Literal["lognormal", "literal"] = Field(
        "lognormal", description="strategy update: log-normal (default) or the paper's additive exp rule")
    episodes: int = Field(2, ge=1, description="episodes per fitness evaluation")
    overflow_ends: float | None = Field(
        None, gt=0.0, json_schema_extra=ADDED,
        description="end a fitness episode once any lattice value exceeds this in magnitude (ours; none: the "
                    "thesis's fitness, steps survived). The ES has no bound penalty, and its best individuals "
                    "survived by a diverging lattice's changing outputs (docs/method.md section 5)")

    @model_validator(mode="after")
    def _even_parents(self) -> "ESSpec":
        if self.mu % 2:
            raise ValueError("mu must be even (parents are paired)")
        return self


class RunSpec(Spec):
    """Everything that determines one run, after defaults, variant and scale."""

    experiment: str = Field("", description="experiment name")
    variant: str = Field("", description="variant name")
    stage: Literal["pretrain", "train"] = Field("train", description="what a job of this experiment does")
    control: Literal["ddqn", "es"] = Field("ddqn", description="control training algorithm")
    seeds: int = Field(10, ge=1, le=10000, description="seeds of the protocol (paper: 10)")
    env: EnvSpec = EnvSpec()
    nca: NCASpec = NCASpec()
    pretrain: PretrainSpec = PretrainSpec()
    ddqn: DDQNSpec = DDQNSpec()
    es: ESSpec = ESSpec()

    def hash_payload(self, **dump_options: Any) -> dict:
        """As :meth:`Spec.hash_payload`, less ``ddqn.td_units`` where it changes nothing (no DDQN
        training, or the mlp, which has no output cells), so that it never splits identical trainings."""
        payload = super().hash_payload(**dump_options)
        if self.stage != "train" or self.control != "ddqn" or self.nca.network == "mlp":
            payload.get("ddqn", {}).pop("td_units", None)
        return payload

    @model_validator(mode="after")
    def _mlp_is_not_pretrained(self) -> "RunSpec":
        if self.nca.network == "mlp" and self.pretrain.method != "none":
            raise ValueError("pretrain.method: the mlp network has no lattice to pre-train; use none")
        return self

    @model_validator(mode="after")
    def _cartpole_only_options(self) -> "RunSpec":
        if self.ddqn.reward != "env" and self.env.id != CARTPOLE:
            raise ValueError(f"ddqn.reward: {self.ddqn.reward} is a CartPole survival reward; use env for "
                             + self.env.id)
        if self.ddqn.backup == "all-actions" and self.env.id != CARTPOLE:
            raise ValueError("ddqn.backup: all-actions steps a settable simulator, CartPole's; use taken for "
                             + self.env.id)
        return self

    @model_validator(mode="after")
    def _cells_fit(self) -> "RunSpec":
        info = ENV_INFO[self.env.id]
        try:
            io_layout(self.nca.height, self.nca.width, info.obs_dim, info.n_actions, self.nca.input_repeat)
        except ValueError as error:
            raise ValueError(f"nca.height/nca.width: {error} ({self.env.id})") from None
        return self

    @property
    def arch(self) -> str:
        """The architecture label of Tables I-II (``mlp`` for the MLP control)."""
        if self.nca.network == "mlp":
            return "mlp"
        pre, post = self.nca.pre_process, self.nca.post_process
        return {(True, True): "new", (False, False): "old",
                (False, True): "new-no-pre-process", (True, False): "new-no-post-process"}[(pre, post)]


class ExperimentEntry(Spec):
    table: str = Field("", description="the paper's table or figure this experiment reproduces")
    title: str = Field("", description="one-line description")
    variants: list[str] = Field(min_length=1, description="names from the top-level variants")
    overrides: dict[str, Any] = Field(default_factory=dict, description="differences from defaults")
    baselines: list[str] = Field(
        default_factory=list,
        description="a sensitivity experiment: its reference variants; every other variant is reported as the "
                    "settings in which it differs from the baseline of the same architecture")

    @model_validator(mode="after")
    def _baselines_are_variants(self) -> "ExperimentEntry":
        unknown = [b for b in self.baselines if b not in self.variants]
        if unknown:
            raise ValueError(f"baselines {unknown} are not among the experiment's variants")
        return self


class ExperimentsFile(Spec):
    defaults: dict[str, Any] = Field(default_factory=dict)
    variants: dict[str, dict[str, Any]] = Field(default_factory=dict)
    experiments: dict[str, ExperimentEntry]
    scales: dict[str, dict[str, Any]] = Field(default_factory=dict)


def deep_merge(base: dict, override: dict) -> dict:
    """Return ``base`` updated recursively with ``override`` (neither is modified)."""
    merged = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def _format_validation(error: ValidationError, where: str) -> str:
    first = error.errors()[0]
    path = ".".join(str(part) for part in first["loc"]) or "(top level)"
    more = len(error.errors()) - 1
    tail = f" (and {more} more)" if more else ""
    return f"{where}: {path}: {first['msg']}{tail}"


class Experiments:
    """A loaded, fully validated experiments.yaml."""

    def __init__(self, raw: ExperimentsFile, source: str):
        self.raw = raw
        self.source = source
        for scale in self.scale_names:
            for name in raw.experiments:
                for variant in raw.experiments[name].variants:
                    self.resolve(name, variant, scale)

    @property
    def names(self) -> list[str]:
        return list(self.raw.experiments)

    @property
    def scale_names(self) -> list[str]:
        return list(self.raw.scales) or ["full"]

    def entry(self, name: str) -> ExperimentEntry:
        if name not in self.raw.experiments:
            raise SpecError(f"unknown experiment {name!r}; known: {', '.join(self.names)}")
        return self.raw.experiments[name]

    def resolve(self, name: str, variant: str, scale: str = "full") -> RunSpec:
        """The resolved spec of one experiment variant at one scale."""
        entry = self.entry(name)
        if variant not in entry.variants:
            raise SpecError(f"experiment {name!r} has no variant {variant!r}; "
                            f"its variants: {', '.join(entry.variants)}")
        if variant not in self.raw.variants:
            raise SpecError(f"{self.source}: experiments.{name}.variants: {variant!r} is not "
                            f"defined under the top-level 'variants'")
        if self.raw.scales and scale not in self.raw.scales:
            raise SpecError(f"unknown scale {scale!r}; known: {', '.join(self.scale_names)}")
        scale_block = dict(self.raw.scales.get(scale, {}))
        per_env = scale_block.pop("per_env", {}) or {}
        if not isinstance(per_env, dict) or not all(isinstance(v, dict) for v in per_env.values()):
            raise SpecError(f"{self.source}: scales.{scale}.per_env: expected a mapping of env id -> overrides")
        merged = deep_merge(self.raw.defaults, entry.overrides)
        merged = deep_merge(merged, self.raw.variants[variant])
        merged = deep_merge(merged, scale_block)
        env = merged.get("env")
        env_id = env.get("id", EnvSpec().id) if isinstance(env, dict) else None
        merged = deep_merge(merged, per_env.get(env_id, {}))
        merged.update(experiment=name, variant=variant)
        try:
            return RunSpec.model_validate(merged)
        except ValidationError as error:
            raise SpecError(_format_validation(
                error, f"{self.source}: experiment {name!r}, variant {variant!r}, scale {scale!r}")) from None


def load_experiments(path: str | Path) -> Experiments:
    """Load and validate an experiments file; raise :class:`SpecError` with one clear message."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"experiments file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        raise SpecError(f"{path}: malformed YAML{where}: {getattr(error, 'problem', error)}") from None
    if not isinstance(data, dict):
        raise SpecError(f"{path}: expected a mapping with 'experiments' at the top level")
    try:
        raw = ExperimentsFile.model_validate(data)
    except ValidationError as error:
        raise SpecError(_format_validation(error, str(path))) from None
    return Experiments(raw, str(path))


def spec_hash(payload: Any) -> str:
    """A stable content hash (hex, 16 chars) of JSON-serialisable data or a pydantic model."""
    if isinstance(payload, Spec):
        payload = payload.hash_payload()
    elif isinstance(payload, BaseModel):
        payload = payload.model_dump(mode="json")
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def spec_differences(base: RunSpec, other: RunSpec) -> dict[str, Any]:
    """The settings (dotted names) in which ``other`` differs from ``base``, with ``other``'s values."""
    a, b = flatten(base), flatten(other)
    return {key: value for key, value in b.items()
            if key not in ("experiment", "variant") and a.get(key) != value}


def flatten(spec: BaseModel | dict, prefix: str = "") -> dict[str, Any]:
    """Flatten a (nested) spec to ``{"nca.height": 8, ...}`` for MLflow params."""
    data = spec.model_dump(mode="json") if isinstance(spec, BaseModel) else spec
    flat: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat
