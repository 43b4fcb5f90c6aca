"""Tests for ncactl.nca (docs/method.md sections 1-2): core step, old/new architectures, I/O, pool."""

from __future__ import annotations

import pytest
import torch

from ncactl.env_facts import ENV_INFO
from ncactl.machine import cpu_vendor
from ncactl.nca import (
    NCA,
    bound_penalty,
    build_nca,
    flat_index,
    io_cells,
    parameter_count,
    read_outputs,
    run_env_step,
    run_steps,
    stack_params,
    update_delta,
)
from ncactl.pool import LatticePool, random_lattices
from ncactl.specs import NCASpec
from tests.conftest import ARCHS

ENVS = {"CartPole-v1": (4, 2), "LunarLander-v3": (8, 4)}


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def build(spec: NCASpec, seed: int = 0, n_obs: int = 4, n_actions: int = 2) -> NCA:
    return NCA(spec, n_obs, n_actions, gen(seed))


def randomise_last_layers(nca: NCA, seed: int, scale: float = 0.3) -> None:
    """Give the zero-initialised layers random values so the NCA actually changes the lattice."""
    g = gen(seed)
    with torch.no_grad():
        for name, param in nca.params.items():
            if name.startswith(("update_", "readout_")):
                param.copy_((torch.rand(param.shape, generator=g) * 2 - 1) * scale)


def inputs_of(nca: NCA) -> tuple[torch.Tensor, torch.Tensor]:
    """(flat input positions [K], slots [K]) of the NCA's control task."""
    positions = flat_index(nca.input_cells, nca.spec.width)
    slots = torch.arange(nca.n_obs).repeat(nca.spec.input_repeat)
    return positions, slots


def step(nca: NCA, x: torch.Tensor, values: torch.Tensor, generator: torch.Generator,
         steps: int | None = None, record: list | None = None) -> torch.Tensor:
    positions, slots = inputs_of(nca)
    return run_steps(nca.stacked(), x, values, positions, slots, nca.spec, steps or nca.spec.steps,
                     generator, record)


def lattice(nca: NCA, batch: int, seed: int, members: int = 1) -> torch.Tensor:
    return random_lattices(batch * members, nca.spec, gen(seed)).view(batch, members, *nca.spec_shape())


def non_input_mask(nca: NCA) -> torch.Tensor:
    """bool [H, W], True where no input cell sits."""
    mask = torch.ones(nca.spec.height, nca.spec.width, dtype=torch.bool)
    mask[nca.input_cells[:, 0], nca.input_cells[:, 1]] = False
    return mask


# ----------------------------------------------------------------------------- fresh NCA, old vs new

def test_fresh_nca_is_identity_on_non_input_cells(make_spec, arch):
    nca = build(make_spec({"nca": arch}).nca)
    x = lattice(nca, 3, seed=1)
    out = step(nca, x, torch.rand(3, 1, 4, generator=gen(2)) * 2 - 1, gen(3))
    keep = non_input_mask(nca)
    assert torch.equal(out[:, :, :-1][..., keep], x[:, :, :-1][..., keep])
    if arch["post_process"]:
        # The post-process writes the output channel from the (unchanged) information channels.
        from ncactl.nca import post_process
        expected = post_process(nca.stacked(), out)[:, :, 0]
        assert torch.allclose(out[:, :, -1], expected, atol=1e-6)
        assert out[:, :, -1].abs().max() > 0  # the readout is random, not zero
    else:
        assert torch.equal(out[:, :, -1][..., keep], x[:, :, -1][..., keep])


def test_input_cells_hold_the_observation(make_spec, arch):
    nca = build(make_spec({"nca": arch}).nca)
    x = lattice(nca, 2, seed=1)
    values = torch.tensor([[[0.3, -0.7, 0.1, 0.9]], [[-0.2, 0.5, -1.0, 0.0]]])
    out = step(nca, x, values, gen(3))
    rows, cols = nca.input_cells[:, 0], nca.input_cells[:, 1]
    held = out[:, 0, :-1, rows, cols]  # [B, C-1, K]
    if not arch["pre_process"]:  # old input: the raw scalar in channel 0, a marker of ones after it
        assert torch.equal(held[:, 0], values[:, 0])
        assert torch.equal(held[:, 1:], torch.ones_like(held[:, 1:]))
    else:  # new input: the per-slot pre-process vector, a function of the observation
        again = step(nca, lattice(nca, 2, seed=9), values, gen(4))[:, 0, :-1, rows, cols]
        assert torch.equal(held, again)
        assert not torch.equal(held[0], held[1])


@pytest.mark.parametrize("post", [True, False], ids=["post", "no-post"])
def test_update_writes_c_minus_1_channels_with_post_process_and_c_without(make_spec, post):
    nca = build(make_spec({"nca": {"post_process": post}}).nca)
    c = nca.spec.channels
    assert nca.params["update_w"].shape[0] == (c - 1 if post else c)
    delta = update_delta(nca.stacked(), lattice(nca, 2, seed=0), nca.spec)
    assert delta.shape == (2, 1, c - 1 if post else c, 6, 6)


def test_with_post_process_only_the_post_process_writes_the_last_channel(make_spec):
    nca = build(make_spec({"nca": {"post_process": True, "fire_rate": 1.0}}).nca)
    with torch.no_grad():
        nca.params["update_b"].fill_(0.5)  # f moves every information channel of every cell
        nca.params["readout_w"].zero_()
        nca.params["readout_b"].fill_(0.25)
    x = lattice(nca, 2, seed=1)
    record: list[torch.Tensor] = []
    out = step(nca, x, torch.zeros(2, 1, 4), gen(0), record=record)
    assert len(record) == nca.spec.steps
    for frame in record[:-1]:  # the f steps leave the output channel alone
        assert torch.equal(frame[:, :, -1], x[:, :, -1])
    assert torch.allclose(out[:, :, -1], torch.full_like(out[:, :, -1], 0.25))
    keep = non_input_mask(nca)
    moved = out[:, :, :-1][..., keep] - x[:, :, :-1][..., keep]
    assert torch.allclose(moved, torch.full_like(moved, 0.5 * (nca.spec.steps - 1)))


def test_without_post_process_f_writes_the_last_channel_every_step(make_spec):
    nca = build(make_spec({"nca": {"post_process": False, "pre_process": False, "fire_rate": 1.0}}).nca)
    with torch.no_grad():
        nca.params["update_b"].fill_(0.5)
    x = lattice(nca, 2, seed=1)
    record: list[torch.Tensor] = []
    step(nca, x, torch.zeros(2, 1, 4), gen(0), record=record)
    assert len(record) == nca.spec.steps
    for k, frame in enumerate(record, start=1):
        assert torch.allclose(frame[:, :, -1], x[:, :, -1] + 0.5 * k)


# ----------------------------------------------------------------------------- parameter counts

@pytest.mark.parametrize("env_id", list(ENVS))
@pytest.mark.parametrize("size", ["default", "tiny"])
def test_parameter_counts_of_the_four_variants_within_15_percent(make_spec, env_id, size):
    n_obs, n_actions = ENVS[env_id]
    base = NCASpec() if size == "default" else make_spec().nca
    counts = {}
    for name, (pre, post) in ARCHS.items():
        spec = base.model_copy(update=dict(pre_process=pre, post_process=post))
        counts[name] = parameter_count(spec, n_obs)
        if spec.height >= 8 or env_id == "CartPole-v1":  # 6x6 has no room for 4 outputs off 8 inputs
            assert build(spec, n_obs=n_obs, n_actions=n_actions).n_parameters() == counts[name]
    assert max(counts.values()) <= 1.15 * min(counts.values()), counts


def test_parameter_matching_off_lets_variants_differ(make_spec):
    """The 15% check above can fail: without matching, the old core is much smaller."""
    new = make_spec({"nca": {"match_parameters": False}}).nca
    old = new.model_copy(update=dict(pre_process=False, post_process=False))
    assert parameter_count(old, 4) < 0.85 * parameter_count(new, 4)


# ----------------------------------------------------------------------------- randomness

def test_fire_mask_comes_from_the_generator(make_spec):
    nca = build(make_spec({"nca": {"fire_rate": 0.5}}).nca)
    randomise_last_layers(nca, seed=5)
    x, values = lattice(nca, 2, seed=1), torch.rand(2, 1, 4, generator=gen(2))
    a = step(nca, x, values, gen(10))
    b = step(nca, x, values, gen(10))
    c = step(nca, x, values, gen(11))
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_fire_rate_one_makes_the_step_deterministic(make_spec, arch):
    nca = build(make_spec({"nca": {**arch, "fire_rate": 1.0}}).nca)
    randomise_last_layers(nca, seed=5)
    x, values = lattice(nca, 2, seed=1), torch.rand(2, 1, 4, generator=gen(2))
    assert torch.equal(step(nca, x, values, gen(10)), step(nca, x, values, gen(11)))


def test_fire_mask_rate_is_respected(make_spec):
    nca = build(make_spec({"nca": {"post_process": False, "pre_process": False, "fire_rate": 0.3}}).nca)
    with torch.no_grad():
        nca.params["update_b"].fill_(1.0)
    x = torch.zeros(400, 1, *nca.spec_shape())
    out = step(nca, x, torch.zeros(400, 1, 4), gen(0), steps=1)
    fired = (out[:, 0, -1] != 0).float().mean()  # the output channel is never clamped
    assert abs(float(fired) - 0.3) < 0.02


# ----------------------------------------------------------------------------- population

@pytest.mark.parametrize("perception", ["learned", "sobel"])
def test_stacked_population_equals_separate_calls(make_spec, arch, perception):
    spec = make_spec({"nca": {**arch, "fire_rate": 1.0, "perception": perception}}).nca
    members = [build(spec, seed=k) for k in range(3)]
    for k, nca in enumerate(members):
        randomise_last_layers(nca, seed=100 + k)
    population = stack_params([{n: p.detach() for n, p in m.params.items()} for m in members])
    x = lattice(members[0], 2, seed=1, members=3)
    values = torch.rand(2, 3, 4, generator=gen(2)) * 2 - 1
    positions, slots = inputs_of(members[0])
    together = run_steps(population, x, values, positions, slots, spec, spec.steps, gen(0))
    for k, nca in enumerate(members):
        alone = step(nca, x[:, k:k + 1], values[:, k:k + 1], gen(0))
        assert torch.allclose(together[:, k:k + 1], alone, atol=1e-6, rtol=1e-5)
    # and the members really are different NCAs
    assert not torch.allclose(together[:, 0], together[:, 1])


def test_run_env_step_reads_scaled_last_channel_at_output_cells(make_spec):
    nca = build(make_spec({"nca": {"fire_rate": 1.0}}).nca)
    randomise_last_layers(nca, seed=3)
    x = lattice(nca, 2, seed=1)
    obs = torch.rand(2, 1, 4, generator=gen(2))
    after, q = run_env_step(nca.stacked(), x, obs, nca, gen(0))
    assert q.shape == (2, 1, 2)
    expected = after[:, :, -1, nca.output_cells[:, 0], nca.output_cells[:, 1]] * nca.spec.q_scale
    assert torch.equal(q, expected)
    assert torch.equal(read_outputs(after, nca.output_cells) * nca.spec.q_scale, q)


def test_dueling_readout_splits_value_and_action_gap(make_spec):
    """dueling: mean_a Q = q_scale * mean_a(o), and the gap Q_0 - Q_1 = advantage_scale * (o_0 - o_1)."""
    spec = make_spec({"nca": {"fire_rate": 1.0, "q_readout": "dueling", "q_scale": 50.0,
                              "advantage_scale": 5.0}}).nca
    nca = build(spec)
    randomise_last_layers(nca, seed=3)
    x = lattice(nca, 2, seed=1)
    after, q = run_env_step(nca.stacked(), x, torch.rand(2, 1, 4, generator=gen(2)), nca, gen(0))
    o = read_outputs(after, nca.output_cells)
    assert torch.allclose(q.mean(dim=-1), 50.0 * o.mean(dim=-1), atol=1e-5)
    assert torch.allclose(q[..., 0] - q[..., 1], 5.0 * (o[..., 0] - o[..., 1]), atol=1e-5)
    assert not torch.allclose(q, 50.0 * o)


# ----------------------------------------------------------------------------- bound penalty

def test_bound_penalty_zero_inside_the_bound(make_spec):
    spec = make_spec().nca
    x = (torch.rand(3, 1, *(spec.channels, 6, 6), generator=gen(0)) * 2 - 1) * spec.bound
    assert float(bound_penalty(x, spec)) == 0.0


def test_bound_penalty_hand_case(make_spec):
    spec = make_spec({"nca": {"bound": 5.0, "bound_weight": 100.0}}).nca
    x = torch.tensor([6.0, -7.0, 0.0, 5.0])  # overflow 1, -2, 0, 0 -> mean square 5/4
    assert float(bound_penalty(x, spec)) == pytest.approx(125.0)
    assert float(bound_penalty(torch.tensor([5.5]), spec)) == pytest.approx(25.0)


def test_bound_penalty_gradient_points_back_inside(make_spec):
    spec = make_spec().nca
    x = torch.tensor([6.0, -6.0, 1.0], requires_grad=True)
    bound_penalty(x, spec).backward()
    assert x.grad[0] > 0 and x.grad[1] < 0 and x.grad[2] == 0


# ----------------------------------------------------------------------------- lattice pool

def test_pool_starts_uniform_in_init_range(make_spec):
    spec = make_spec().nca
    pool = LatticePool(200, spec, gen(0))
    assert pool.lattices.shape == (200, spec.channels, 6, 6)
    assert pool.lattices.abs().max() <= spec.init_range
    assert pool.lattices.abs().max() > 0.9 * spec.init_range


def test_pool_sample_swaps_fresh_lattices_and_put_back_writes(make_spec):
    spec = make_spec().nca
    pool = LatticePool(8, spec, gen(0))
    before = pool.lattices.clone()
    index, x = pool.sample(4, 1)
    assert len(set(index.tolist())) == 4
    assert not torch.equal(x[0], before[index[0]])  # the fresh one
    assert torch.equal(x[1:], before[index[1:]])
    assert pool.put_back(index, x + 1.0) == 0
    assert torch.equal(pool.lattices[index], x + 1.0)
    untouched = torch.ones(8, dtype=torch.bool)
    untouched[index] = False
    assert torch.equal(pool.lattices[untouched], before[untouched])


def test_pool_never_takes_back_nan_or_inf(make_spec):
    spec = make_spec().nca
    pool = LatticePool(8, spec, gen(0))
    index, x = pool.sample(4, 0)
    x = x.clone()
    x[0, 0, 0, 0] = float("nan")
    x[2, 3, 1, 2] = float("inf")
    x[3, 1, 4, 4] = -float("inf")
    good = x[1].clone()
    assert pool.put_back(index, x) == 3
    assert pool.nonfinite_replaced == 3
    assert torch.isfinite(pool.lattices).all()
    assert torch.equal(pool.lattices[index[1]], good)
    assert pool.lattices[index[[0, 2, 3]]].abs().max() <= spec.init_range  # fresh ones
    index, x = pool.sample(2, 0)
    x[:] = float("nan")
    assert pool.put_back(index, x) == 2
    assert pool.nonfinite_replaced == 5
    assert torch.isfinite(pool.lattices).all()


# ----------------------------------------------------------------------------- a run's network

@pytest.mark.parametrize(("env_id", "network"), [("CartPole-v1", "nca"), ("LunarLander-v3", "nca"),
                                                 ("LunarLander-v3", "mlp")])
def test_build_nca_sizes_the_network_for_its_environment_and_loads_a_state(make_spec, env_id, network):
    spec = make_spec({"env": {"id": env_id}, "nca": {"height": 8, "width": 8, "network": network},
                      "pretrain": {"method": "none" if network == "mlp" else "standard"}})
    a, again, other = build_nca(spec, 3), build_nca(spec, 3), build_nca(spec, 4)
    assert (a.n_obs, a.n_actions) == (ENV_INFO[env_id].obs_dim, ENV_INFO[env_id].n_actions)
    assert all(torch.equal(v, again.params[k]) for k, v in a.params.items())  # the seed's init stream
    assert any(not torch.equal(v, other.params[k]) for k, v in a.params.items())
    loaded = build_nca(spec, 3, other.snapshot())
    assert all(torch.equal(v, other.params[k]) for k, v in loaded.params.items())


def test_snapshot_is_a_detached_copy(tiny_spec):
    nca = build_nca(tiny_spec, 0)
    snapshot = nca.snapshot()
    assert snapshot.keys() == nca.params.keys() and not any(v.requires_grad for v in snapshot.values())
    with torch.no_grad():
        for param in nca.params.values():
            param.add_(1.0)
    assert all(torch.equal(snapshot[k] + 1.0, v.detach()) for k, v in nca.params.items())


# ----------------------------------------------------------------------------- I/O cells

@pytest.mark.parametrize("env_id", list(ENVS))
@pytest.mark.parametrize("size", [6, 8, 12])
@pytest.mark.parametrize("repeat", [1, 2])
def test_io_cells(env_id, size, repeat):
    n_obs, n_actions = ENVS[env_id]
    assert (ENV_INFO[env_id].obs_dim, ENV_INFO[env_id].n_actions) == (n_obs, n_actions)
    spec = NCASpec(height=size, width=size, input_repeat=repeat)
    try:
        inputs, outputs = io_cells(spec, n_obs, n_actions)
    except ValueError:
        # only lattices too small for the task may refuse; 8x8 (the default) must fit both envs
        assert size == 6 and (env_id == "LunarLander-v3" or repeat == 2)
        return
    assert inputs.shape == (n_obs * repeat, 2) and outputs.shape == (n_actions, 2)
    cells_in = {tuple(c) for c in inputs.tolist()}
    cells_out = {tuple(c) for c in outputs.tolist()}
    assert len(cells_in) == n_obs * repeat
    assert len(cells_out) == n_actions
    assert not cells_in & cells_out
    for r, c in cells_in | cells_out:
        assert 0 <= r < size and 0 <= c < size


def test_io_cells_cartpole_on_the_tiny_lattice(make_spec):
    nca = build(make_spec().nca, n_obs=4, n_actions=2)
    assert nca.input_cells.shape == (4, 2) and nca.output_cells.shape == (2, 2)


def test_io_cells_lunarlander_on_the_default_lattice():
    nca = build(NCASpec(), n_obs=8, n_actions=4)
    assert nca.input_cells.shape == (8, 2) and nca.output_cells.shape == (4, 2)


# ----------------------------------------------------------------------------- perception, boundary

def test_sobel_perception_runs_and_has_no_perception_parameters(make_spec, arch):
    nca = build(make_spec({"nca": {**arch, "perception": "sobel"}}).nca)
    assert "perceive_w" not in nca.params
    randomise_last_layers(nca, seed=1)
    x = lattice(nca, 2, seed=1)
    out = step(nca, x, torch.rand(2, 1, 4, generator=gen(2)), gen(0))
    assert out.shape == x.shape and torch.isfinite(out).all()
    assert not torch.equal(out, x)


def test_sobel_perception_sees_gradients(make_spec):
    """Sobel-x of a horizontal ramp is constant inside the lattice and f turns it into an update."""
    nca = build(make_spec({"nca": {"perception": "sobel", "pre_process": False, "post_process": False,
                                   "fire_rate": 1.0}}).nca)
    ramp = torch.arange(6.0).view(1, 1, 1, 1, 6).expand(1, 1, 6, 6, 6).clone()
    flat = update_delta(nca.stacked(), ramp, nca.spec)
    assert flat.shape == (1, 1, 6, 6, 6)
    # update_w is zero in a fresh NCA, so probe the perception through the hidden layer instead
    with torch.no_grad():
        nca.params["hidden_w"].zero_()
        nca.params["hidden_b"].zero_()
        nca.params["hidden_w"][0, 1] = 1.0  # channel 0's Sobel-x response
        nca.params["update_w"].zero_()
        nca.params["update_w"][0, 0] = 1.0
    delta = update_delta(nca.stacked(), ramp, nca.spec)[0, 0, 0]
    assert torch.allclose(delta[1:-1, 1:-1], torch.full((4, 4), 1.0))


@pytest.mark.parametrize("perception", ["learned", "sobel"])
def test_circular_boundary_wraps(make_spec, perception):
    """With circular boundary and no input cells, stepping commutes with rolling the lattice."""
    spec = make_spec({"nca": {"boundary": "circular", "fire_rate": 1.0, "perception": perception}}).nca
    nca = build(spec)
    randomise_last_layers(nca, seed=4)
    x = lattice(nca, 2, seed=1)
    none, no_slots = torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long)

    def run(lattice_):
        return run_steps(nca.stacked(), lattice_, torch.zeros(2, 1, 0), none, no_slots, spec, 3, gen(0))

    rolled_after = torch.roll(run(x), shifts=(2, 3), dims=(-2, -1))
    after_rolled = run(torch.roll(x, shifts=(2, 3), dims=(-2, -1)))
    assert torch.allclose(rolled_after, after_rolled, atol=1e-6)
    zero = build(spec.model_copy(update=dict(boundary="zero")))
    zero.params.load_state_dict(nca.params.state_dict())
    zero_out = run_steps(zero.stacked(), x, torch.zeros(2, 1, 0), none, no_slots, zero.spec, 3, gen(0))
    assert not torch.allclose(zero_out, run(x))


# ----------------------------------------------------------------------------- gradients

@pytest.mark.parametrize("perception", ["learned", "sobel"])
def test_gradients_reach_every_parameter_after_a_few_steps(make_spec, arch, perception):
    nca = build(make_spec({"nca": {**arch, "perception": perception}}).nca)
    optimiser = torch.optim.Adam(nca.parameters(), lr=1e-2)
    g, fire = gen(1), gen(2)
    reached: set[str] = set()
    first: set[str] = set()
    for k in range(5):  # 3 steps reach every layer (last, then middle, then first); 2 spare
        x = lattice(nca, 4, seed=10 + k)
        values = torch.rand(4, 1, 4, generator=g) * 2 - 1
        out = step(nca, x, values, fire)
        target = values.mean(dim=-1, keepdim=True).expand(-1, -1, 2)
        loss = (read_outputs(out, nca.output_cells) - target).square().mean() + bound_penalty(out, nca.spec)
        optimiser.zero_grad()
        loss.backward()
        got = {n for n, p in nca.params.items() if p.grad is not None and p.grad.abs().sum() > 0}
        if k == 0:
            first = got
        reached |= got
        optimiser.step()
    assert reached == set(nca.params), set(nca.params) - reached
    # the first backward stops at the zero-initialised last layer of the update
    post = {"squeeze_w", "squeeze_b", "expand_w", "expand_b", "readout_w", "readout_b"}
    last = post | {"update_w", "update_b"} if arch["post_process"] else {"update_w", "update_b"}
    assert first == last


def test_channels_last_layout_for_big_batches_equals_the_small_batch_path(make_spec) -> None:
    """Batches of >= 32 lattices run channels_last; split into < 32 they do not: same values and grads."""
    from ncactl.nca import NCA, run_env_step
    from ncactl.pool import random_lattices

    spec = make_spec({"nca": {"fire_rate": 1.0}})
    g = torch.Generator().manual_seed(0)
    nca = NCA(spec.nca, 4, 2, g)
    for p in nca.params.values():
        p.data.normal_(0, 0.3, generator=g)
    x = random_lattices(40, spec.nca, g).unsqueeze(1)
    obs = torch.rand(40, 1, 4, generator=g) * 2 - 1
    _, q_big = run_env_step(nca.stacked(), x, obs, nca, torch.Generator().manual_seed(1))
    grads_big = torch.autograd.grad(q_big.square().sum(), list(nca.params.values()))
    parts = [run_env_step(nca.stacked(), x[i:i + 20], obs[i:i + 20], nca, torch.Generator().manual_seed(1))[1]
             for i in (0, 20)]
    q_small = torch.cat(parts)
    grads_small = torch.autograd.grad(q_small.square().sum(), list(nca.params.values()))
    torch.testing.assert_close(q_big, q_small, rtol=1e-5, atol=1e-5)
    for big, small in zip(grads_big, grads_small, strict=True):
        torch.testing.assert_close(big, small, rtol=1e-4, atol=1e-5)


# ----------------------------------------------------------------------------- fast path, layouts

def test_fire_masks_drawn_in_bulk_are_the_per_step_draws() -> None:
    from ncactl.seeding import EpisodeStreams, uniform, uniform_steps

    torch.testing.assert_close(uniform_steps(5, (3, 2, 1, 7), gen(4)),
                               torch.stack([uniform((3, 2, 1, 7), g) for g in [gen(4)] for _ in range(5)]),
                               rtol=0, atol=0)
    one_by_one, bulk = EpisodeStreams([7, 8, 9]), EpisodeStreams([7, 8, 9])
    expected = torch.stack([one_by_one.rand((3, 1, 1, 1500)) for _ in range(4)])  # crosses a block
    torch.testing.assert_close(uniform_steps(4, (3, 1, 1, 1500), bulk), expected, rtol=0, atol=0)


def assert_bitwise_on_intel(a: torch.Tensor, b: torch.Tensor) -> None:
    """Bit for bit where it was measured to hold (Intel Xeon, MKL's Intel path); on other CPUs (an
    AMD EPYC: MKL and oneDNN take other code paths for other shapes) equal up to float32 rounding."""
    if cpu_vendor() == "GenuineIntel":
        assert torch.equal(a, b)
    else:
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("batch, members", [(3, 1), (40, 1), (40, 2)])
def test_the_fast_step_equals_the_literal_step_bit_for_bit(make_spec, arch, batch, members) -> None:
    """Clamping once with a masked update, bulk fire masks and the matmul layers (run_steps
    without ``record``) give exactly the numbers of clamping before every step with one mask
    draw per step (the path ``record`` takes), gradients included."""
    spec = make_spec({"nca": {**arch, "fire_rate": 0.5}}).nca
    ncas = [build(spec, seed=k) for k in range(members)]
    for k, nca in enumerate(ncas):
        randomise_last_layers(nca, seed=20 + k)
    leaves = [p for nca in ncas for p in nca.params.values()]
    params = stack_params([dict(nca.params) for nca in ncas])
    x = lattice(ncas[0], batch, seed=1, members=members)
    values = torch.rand(batch, members, 4, generator=gen(2)) * 2 - 1
    positions, slots = inputs_of(ncas[0])
    fast = run_steps(params, x, values, positions, slots, spec, spec.steps, gen(3))
    literal = run_steps(params, x, values, positions, slots, spec, spec.steps, gen(3), record=[])
    assert torch.equal(fast, literal)
    probe = torch.rand(fast.shape, generator=gen(4))
    for a, b in zip(torch.autograd.grad((fast * probe).sum(), leaves),
                    torch.autograd.grad((literal * probe).sum(), leaves), strict=True):
        assert torch.equal(a, b)
    with torch.no_grad():  # the inference kernels (matmul layers, im2col perception) too
        assert_bitwise_on_intel(run_steps(params, x, values, positions, slots, spec, spec.steps, gen(3)), literal.detach())


@pytest.mark.parametrize("members", [1, 3])
def test_cells_layout_gives_a_lattice_the_same_numbers_in_any_batch(make_spec, arch, members) -> None:
    """layout="cells" (evaluation): a lattice's result does not depend on the lattices beside it,
    bit for bit, in a batch of 1, 3 or 40 (im2col and conv perception) and in a population."""
    from ncactl.seeding import EpisodeStreams

    spec = make_spec({"nca": {**arch, "fire_rate": 0.5}}).nca
    ncas = [build(spec, seed=k) for k in range(members)]
    for k, nca in enumerate(ncas):
        randomise_last_layers(nca, seed=30 + k)
    params = stack_params([{n: p.detach() for n, p in nca.params.items()} for nca in ncas])
    x = lattice(ncas[0], 40, seed=1, members=members)
    values = torch.rand(40, members, 4, generator=gen(2)) * 2 - 1
    positions, slots = inputs_of(ncas[0])
    seeds = torch.arange(40 * members).view(40, members)

    def run(rows, cols=slice(None)):
        chosen = {k: v[cols] for k, v in params.items()}
        streams = EpisodeStreams(seeds[rows][:, cols].reshape(-1).tolist())
        with torch.inference_mode():
            return run_steps(chosen, x[rows][:, cols], values[rows][:, cols], positions, slots, spec, spec.steps,
                             streams, layout="cells")

    everything = run(torch.arange(40))
    for rows in (torch.tensor([0]), torch.tensor([5, 2, 39]), torch.arange(40)):
        assert_bitwise_on_intel(run(rows), everything[rows])
    if members > 1:
        assert_bitwise_on_intel(run(torch.tensor([4]), slice(1, 2)), everything[4:5, 1:2])
    with torch.inference_mode():  # the same step as the training layout, up to rounding
        auto = run_steps(params, x, values, positions, slots, spec, spec.steps, EpisodeStreams(seeds.reshape(-1).tolist()))
    torch.testing.assert_close(everything, auto, rtol=1e-4, atol=1e-5)
