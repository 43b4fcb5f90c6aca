"""The whole training path on a CUDA GPU (``--device cuda``), where one is present; skipped without.

The CLI's refusal of ``--device cuda`` on a machine without one is in test_protocol.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ncactl.ddqn import train_ddqn
from ncactl.es import train_es
from ncactl.evaluate import run_episodes
from ncactl.nca import NCA
from ncactl.pretrain import pretrain
from ncactl.seeding import episode_seeds, numpy_rng

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@cuda
def test_pretraining_and_ddqn_run_on_the_gpu_and_return_cpu_weights(tiny_spec) -> None:
    spec = tiny_spec.model_copy(update={"pretrain": tiny_spec.pretrain.model_copy(update={"method": "implicit"})})
    pre = pretrain(spec, 0, device="cuda")
    assert all(v.device.type == "cpu" for v in pre.state.values())
    result = train_ddqn(spec, 0, pre.state, device="cuda")
    assert all(v.device.type == "cpu" and torch.isfinite(v).all() for v in result.state.values())
    assert len(result.curve_scores) > 0
    on_cpu = train_ddqn(spec, 0, pre.state)
    assert len(on_cpu.curve_scores) == len(result.curve_scores)


@cuda
def test_es_fitness_runs_on_the_gpu(tiny_spec) -> None:
    spec = tiny_spec.model_copy(update={"control": "es", "es": tiny_spec.es.model_copy(update={"generations": 2, "mu": 2})})
    state = {k: v.detach() for k, v in NCA(spec.nca, 4, 2, torch.Generator().manual_seed(0)).params.items()}
    result = train_es(spec, 0, state, device="cuda")
    assert len(result.curve_scores) == 2 and all(v.device.type == "cpu" for v in result.state.values())


@cuda
def test_gpu_episodes_score_like_cpu_episodes(tiny_spec) -> None:
    """Not bit for bit (other kernels), but the same episodes: lengths within a few steps."""
    nca = NCA(tiny_spec.nca, 4, 2, torch.Generator().manual_seed(0))
    seeds = episode_seeds(numpy_rng(0, "eval"), 4, evaluation=True).reshape(-1, 1)
    cpu = run_episodes(nca.stacked(), nca, "CartPole-v1", seeds, 50)
    gpu_nca = NCA(tiny_spec.nca, 4, 2, torch.Generator().manual_seed(0)).to("cuda")
    gpu = run_episodes(gpu_nca.stacked(), gpu_nca, "CartPole-v1", seeds, 50)
    assert np.abs(cpu.length - gpu.length).max() <= 5
