"""Shared test fixtures: one torch thread, a tiny run spec, and the architecture x method family."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

from ncactl.specs import RunSpec, deep_merge

torch.set_num_threads(1)

TINY = {
    "env": {"id": "CartPole-v1", "max_steps": 50},
    "nca": {"height": 6, "width": 6, "channels": 6, "perception_width": 8, "hidden_width": 8,
            "pre_process_width": 4, "steps": 4},
    "pretrain": {"steps": 5, "batch": 4, "pool_size": 8, "fresh_per_batch": 1, "corr_steps": 8,
                 "corr_warmup": 2, "input_period": 4, "xi_every": 2},
    "ddqn": {"steps": 6, "batch": 4, "lattices": 2, "lattice_pool": 16, "early_memory": 10,
             "memory": 50, "validate_every": 3, "validate_episodes": 2, "eps_steps": 4},
}

ARCHS = {  # Table II labels -> (pre_process, post_process)
    "new": (True, True),
    "new-no-pre-process": (False, True),
    "new-no-post-process": (True, False),
    "old": (False, False),
}
METHODS = ("standard", "implicit", "explicit")


@pytest.fixture
def tiny_spec() -> RunSpec:
    """A RunSpec small enough that every training loop runs in well under a second."""
    return RunSpec.model_validate(TINY)


@pytest.fixture
def make_spec() -> Callable[..., RunSpec]:
    """``make_spec({"nca": {"fire_rate": 1.0}})``: the tiny spec with validated overrides."""

    def make(overrides: dict | None = None) -> RunSpec:
        return RunSpec.model_validate(deep_merge(TINY, overrides or {}))

    return make


@pytest.fixture(params=list(ARCHS), ids=list(ARCHS))
def arch(request) -> dict:
    """One of the four architecture variants, as an ``nca`` override block."""
    pre, post = ARCHS[request.param]
    return {"pre_process": pre, "post_process": post}


@pytest.fixture(params=METHODS)
def method(request) -> str:
    """One of the three pre-training methods."""
    return request.param
