"""Benchmark 1: matmul peak and NCA step throughput, with candidate fast paths.

An NCA step's cost is f(perceive(x)): a 3x3 perception and two per-cell layers on every cell.
The naive reference is what ``ncactl.nca.update_delta`` does with ``NCASpec(perception="sobel")``:
a depthwise 3x3 conv with fixed identity/Sobel/Laplacian filters (4C outputs), a 1x1 conv and a
1x1 conv, NCHW. The candidates, each checked against its own reference (forward values and
gradients with respect to the lattice and every trainable tensor):

- sobel family (reference: ncactl sobel): the fixed depthwise filters and the first 1x1 layer
  are one linear map, folded exactly into a single full 3x3 conv (NCHW and channels-last);
- learned family (reference: ncactl learned, the project's default, on the layout training gives
  it: cells-last from 32 lattices, so its 1x1 layers are matmuls): ncactl's training path (population
  grouped convs with P = 1), plain convs without the population reshapes, channels-last,
  channels-last 3x3 conv + the 1x1 layers as matmuls on the NHWC buffer, unfold + matmul,
  torch.compile, and ncactl under no_grad instead of inference_mode;
- ncactl's whole NCA step in context (run_env_step: clamp, fire mask, residual, post-process),
  per NCA step.

FLOPs are counted from the layer shapes, 2 * in * out per cell and layer (in = 9 * C for a 3x3
conv, 9 for a depthwise filter); fwd+bwd adds the input gradient of every layer and the weight
gradient of every trainable layer.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from benchmarks import fast_nca
from benchmarks.harness import LoadMonitor, Result, interleaved
from ncactl import nca, pool
from ncactl.specs import NCASpec

BATCHES = (1, 32, 256)
COMPILE_BATCHES = (256,)


# ----------------------------------------------------------------------------- matmul peak

def matmul_peak(sizes: tuple[int, ...] = (1024, 2048), reps: int = 5) -> tuple[float, dict[int, float]]:
    """fp32 matmul GFLOP/s on the current thread count: (best median over sizes, per size)."""
    per_size = {}
    for n in sizes:
        a, b = torch.randn(n, n), torch.randn(n, n)
        out = torch.empty(n, n)
        timing = interleaved({"mm": lambda a=a, b=b, out=out: torch.mm(a, b, out=out)}, reps=reps, chunk_s=0.1)
        per_size[n] = 2 * n**3 / timing["mm"].median / 1e9
    return max(per_size.values()), per_size


# ----------------------------------------------------------------------------- FLOPs

@dataclass(frozen=True)
class Layer:
    fan_in: int
    fan_out: int
    trainable: bool = True


def layers_of(family: str, c: int, perception: int, hidden: int, written: int, folded: bool = False) -> list[Layer]:
    if family == "sobel" and not folded:
        return [Layer(9, 4 * c, trainable=False), Layer(4 * c, hidden), Layer(hidden, written)]
    if family == "sobel":
        return [Layer(9 * c, hidden), Layer(hidden, written)]
    return [Layer(9 * c, perception), Layer(perception, hidden), Layer(hidden, written)]


def flops_per_cell(layers: list[Layer], backward: bool) -> int:
    forward = sum(2 * la.fan_in * la.fan_out for la in layers)
    if not backward:
        return forward
    return 2 * forward + sum(2 * la.fan_in * la.fan_out for la in layers if la.trainable)


# ----------------------------------------------------------------------------- candidates

@dataclass
class Candidate:
    """A way to compute dx = f(perceive(x)) for one lattice batch.

    ``inputs`` are leaf tensors in the candidate's own layout, ``names`` their canonical names
    (``x`` or an ncactl parameter name); ``fn(*inputs)`` returns dx as [B, C_w, H, W] (any
    memory format).
    """

    name: str
    family: str
    fn: Callable[..., Tensor]
    inputs: tuple[Tensor, ...]
    names: tuple[str, ...]
    layers: list[Layer]
    forward_only: bool = False
    note: str = ""


def _bank4() -> Tensor:
    """The four fixed 3x3 filters (identity, Sobel x, Sobel y, Laplacian) of ncactl: [4, 3, 3]."""
    return nca._sobel_bank(1)[:, 0]


def folded_sobel_weight(hidden_w: Tensor, bank4: Tensor) -> Tensor:
    """Fold the depthwise bank into the first 1x1 layer: [O, 4C] x [4, 3, 3] -> [O, C, 3, 3].

    ncactl's depthwise output channel 4c + k is filter k on input channel c, so the composite
    weight of (o, c) is sum_k hidden_w[o, 4c + k] * bank_k.
    """
    o, four_c = hidden_w.shape
    return torch.einsum("ock,kij->ocij", hidden_w.view(o, four_c // 4, 4), bank4)


def sobel_folded(x: Tensor, hidden_w: Tensor, hidden_b: Tensor, update_w: Tensor, update_b: Tensor,
                 bank4: Tensor) -> Tensor:
    hidden = F.relu(F.conv2d(x, folded_sobel_weight(hidden_w, bank4), hidden_b, padding=1))
    return F.conv2d(hidden, update_w[:, :, None, None], update_b)


def learned_plain(x: Tensor, pw: Tensor, pb: Tensor, hw: Tensor, hb: Tensor, uw: Tensor, ub: Tensor) -> Tensor:
    """The learned NCA for one parameter set: 3x3 conv, 1x1, 1x1 (weights [O, I, 1, 1])."""
    y = F.relu(F.conv2d(x, pw, pb, padding=1))
    y = F.relu(F.conv2d(y, hw, hb))
    return F.conv2d(y, uw, ub)


def learned_cl_matmul(x: Tensor, pw: Tensor, pb: Tensor, hw: Tensor, hb: Tensor, uw: Tensor, ub: Tensor) -> Tensor:
    """3x3 conv on a channels-last lattice; the per-cell layers as matmuls on its NHWC buffer.

    Args:
        x: [B, C, H, W] in torch.channels_last; hw: [O, I]; uw: [O, I].
    """
    y = F.relu(F.conv2d(x, pw, pb, padding=1))
    b, k, h, w = y.shape
    cells = y.permute(0, 2, 3, 1).reshape(b * h * w, k)  # a view when y is channels-last
    cells = torch.relu(torch.addmm(hb, cells, hw.t()))
    cells = torch.addmm(ub, cells, uw.t())
    return cells.view(b, h, w, -1).permute(0, 3, 1, 2)


def learned_unfold(x: Tensor, w1: Tensor, pb: Tensor, hw: Tensor, hb: Tensor, uw: Tensor, ub: Tensor) -> Tensor:
    """im2col (unfold) + three matmuls; w1: [O, 9C]."""
    b, c, h, w = x.shape
    cols = F.unfold(x, 3, padding=1).transpose(1, 2).reshape(b * h * w, 9 * c)
    cells = torch.relu(torch.addmm(pb, cols, w1.t()))
    cells = torch.relu(torch.addmm(hb, cells, hw.t()))
    cells = torch.addmm(ub, cells, uw.t())
    return cells.view(b, h * w, -1).transpose(1, 2).reshape(b, -1, h, w)


def random_params(spec: NCASpec, generator: torch.Generator) -> dict[str, Tensor]:
    """Core parameters of one NCA (no population dim), every tensor U(+-1/sqrt(fan_in)).

    The zero-initialised update layer gets the same law, so gradients and outputs are generic.
    """
    params = nca.init_params(spec, 4, generator)
    out = {}
    for name in ("perceive_w", "perceive_b", "hidden_w", "hidden_b", "update_w", "update_b"):
        if name not in params:
            continue
        weight = params[name.replace("_b", "_w")]
        bound = 1.0 / math.sqrt(math.prod(weight.shape[1:]))
        out[name] = (torch.rand(params[name].shape, generator=generator) * 2 - 1) * bound
    return out


def _leaf(t: Tensor, memory_format=torch.contiguous_format) -> Tensor:
    return t.detach().clone().contiguous(memory_format=memory_format)


def candidates(spec: NCASpec, x: Tensor, learned: dict[str, Tensor], sobel: dict[str, Tensor],
               compile_fn: Callable | None) -> list[Candidate]:
    """Every candidate for the lattice batch x [B, C, H, W] (references first in each family)."""
    c, written = spec.channels, learned["update_w"].shape[0]
    per, hid = spec.perception_width, spec.hidden_width
    sobel_spec = spec.model_copy(update={"perception": "sobel"})
    learned_spec = spec.model_copy(update={"perception": "learned"})
    bank4 = _bank4()
    s_layers = layers_of("sobel", c, per, hid, written)
    f_layers = layers_of("sobel", c, per, hid, written, folded=True)
    l_layers = layers_of("learned", c, per, hid, written)

    def ncactl_fn(spec_, update_delta=nca.update_delta):
        names = [k for k in ("perceive_w", "perceive_b", "hidden_w", "hidden_b", "update_w", "update_b")
                 if k in (learned if spec_.perception == "learned" else sobel)]

        def fn(x5, *weights):
            return update_delta(dict(zip(names, weights, strict=True)), x5, spec_)[:, 0]
        return fn

    s_names = ("x", "hidden_w", "hidden_b", "update_w", "update_b")
    l_names = ("x", "perceive_w", "perceive_b", "hidden_w", "hidden_b", "update_w", "update_b")
    s_ncactl = (_leaf(x.unsqueeze(1)), *(_leaf(sobel[k].unsqueeze(0)) for k in s_names[1:]))
    # the layout training gives update_delta (run_steps: cells-last from nca.CELLS_LAST_FROM lattices)
    trained = nca.cells_last(x.unsqueeze(1)) if x.shape[0] >= nca.CELLS_LAST_FROM else _leaf(x.unsqueeze(1))
    l_ncactl = (trained, *(_leaf(learned[k].unsqueeze(0)) for k in l_names[1:]))
    l_conv = (_leaf(x), _leaf(learned["perceive_w"]), _leaf(learned["perceive_b"]),
              _leaf(learned["hidden_w"][:, :, None, None]), _leaf(learned["hidden_b"]),
              _leaf(learned["update_w"][:, :, None, None]), _leaf(learned["update_b"]))
    cl = torch.channels_last
    l_conv_cl = (_leaf(x, cl), _leaf(learned["perceive_w"], cl), _leaf(learned["perceive_b"]),
                 _leaf(learned["hidden_w"][:, :, None, None], cl), _leaf(learned["hidden_b"]),
                 _leaf(learned["update_w"][:, :, None, None], cl), _leaf(learned["update_b"]))
    l_mm = (_leaf(x, cl), _leaf(learned["perceive_w"], cl), _leaf(learned["perceive_b"]),
            _leaf(learned["hidden_w"]), _leaf(learned["hidden_b"]), _leaf(learned["update_w"]),
            _leaf(learned["update_b"]))
    l_unfold = (_leaf(x), _leaf(learned["perceive_w"].reshape(per, -1)), *(_leaf(v) for v in l_mm[2:]))
    s_fold = (_leaf(x), *(_leaf(sobel[k]) for k in s_names[1:]))
    s_fold_cl = (_leaf(x, cl), *(_leaf(sobel[k]) for k in s_names[1:]))

    def fold(x_, hw, hb, uw, ub):
        return sobel_folded(x_, hw, hb, uw, ub, bank4)

    out = [
        Candidate("sobel: ncactl (naive reference)", "sobel", ncactl_fn(sobel_spec), s_ncactl, s_names, s_layers),
        Candidate("sobel: folded 3x3 conv NCHW", "sobel", fold, s_fold, s_names, f_layers),
        Candidate("sobel: folded 3x3 conv channels_last", "sobel", fold, s_fold_cl, s_names, f_layers),
        Candidate("sobel: update_delta_fast (drop-in)", "sobel", ncactl_fn(sobel_spec, fast_nca.update_delta_fast),
                  s_ncactl, s_names, f_layers),
        Candidate("learned: ncactl training path (reference)", "learned", ncactl_fn(learned_spec), l_ncactl, l_names, l_layers),
        Candidate("learned: plain convs NCHW", "learned", learned_plain, l_conv, l_names, l_layers),
        Candidate("learned: channels_last convs", "learned", learned_plain, l_conv_cl, l_names, l_layers),
        Candidate("learned: channels_last 3x3 + matmul 1x1", "learned", learned_cl_matmul, l_mm, l_names, l_layers),
        Candidate("learned: unfold + matmul", "learned", learned_unfold, l_unfold, l_names, l_layers),
        Candidate("learned: update_delta_fast (drop-in)", "learned",
                  ncactl_fn(learned_spec, fast_nca.update_delta_fast), l_ncactl, l_names, l_layers),
    ]
    if compile_fn is not None:
        out.append(Candidate("learned: torch.compile(plain convs)", "learned", compile_fn, l_conv, l_names, l_layers,
                             note="compiled for this batch size"))
    return out


# ----------------------------------------------------------------------------- equality

def _run(cand: Candidate, backward: bool, probe: Tensor):
    """Forward output, and the gradients of <output, probe> w.r.t. every input when ``backward``."""
    if not backward:
        with torch.inference_mode():
            return cand.fn(*cand.inputs), None
    leaves = [t.detach().clone(memory_format=torch.preserve_format).requires_grad_(True) for t in cand.inputs]
    out = cand.fn(*leaves)
    grads = torch.autograd.grad((out * probe).sum(), leaves)
    return out.detach(), dict(zip(cand.names, grads, strict=True))


def max_abs_diff(cand: Candidate, ref: Candidate, backward: bool, probe: Tensor) -> tuple[float, float]:
    """(max |diff|, worst relative diff) over the output and, with backward, every gradient.

    The relative diff of a tensor is its max |diff| over its own max |reference| (weight
    gradients sum over every cell of the batch, so their scale grows with it).
    """
    out, grads = _run(cand, backward, probe)
    ref_out, ref_grads = _run(ref, backward, probe)
    pairs = [(out, ref_out)]
    if backward:
        pairs += [(grads[n], ref_grads[n]) for n in cand.names]
    diffs = [float((a.reshape(-1) - b.reshape(-1)).abs().max()) for a, b in pairs]
    relative = [d / max(float(b.abs().max()), 1e-30) for d, (_, b) in zip(diffs, pairs, strict=True)]
    return max(diffs), max(relative)


def is_exact(diff: float, relative: float) -> bool:
    """Equal within fp32 tolerance: reassociation error, 1e-4 of each tensor's largest value."""
    return diff <= 1e-6 or relative <= 1e-4


# ----------------------------------------------------------------------------- timing

def timed_call(cand: Candidate, backward: bool, probe: Tensor) -> Callable[[], object]:
    if not backward:
        def forward():
            with torch.inference_mode():
                return cand.fn(*cand.inputs)
        return forward
    leaves = [t.detach().clone(memory_format=torch.preserve_format).requires_grad_(True) for t in cand.inputs]

    def forward_backward():
        return torch.autograd.grad((cand.fn(*leaves) * probe).sum(), leaves)
    return forward_backward


def step_in_context(spec: NCASpec, batch: int, generator: torch.Generator):
    """ncactl's whole env step (run_env_step: clamp, fire mask, residual, post-process).

    Returns:
        (as-is call, call with update_delta_fast patched in, max |diff| of their outputs).
    """
    module = nca.NCA(spec, 4, 2, generator)
    params = {k: v.detach().unsqueeze(0) for k, v in module.params.items()}
    for name in ("update_w", "update_b", "readout_w", "readout_b"):
        params[name] = (torch.rand(params[name].shape, generator=generator) * 2 - 1) * 0.2
    x = pool.random_lattices(batch, spec, generator).unsqueeze(1)
    obs = torch.rand(batch, 1, 4, generator=generator) * 2 - 1

    def as_is(seed: int = 1):
        with torch.inference_mode():
            return nca.run_env_step(params, x, obs, module, torch.Generator().manual_seed(seed))

    def fast(seed: int = 1):
        with fast_nca.patched():
            return as_is(seed)

    (x_ref, q_ref), (x_fast, q_fast) = as_is(), fast()
    diff = max(float((x_ref - x_fast).abs().max()), float((q_ref - q_fast).abs().max()))
    relative = diff / max(float(x_ref.abs().max()), float(q_ref.abs().max()))
    return as_is, fast, diff, relative


def compile_candidate(batch: int, inputs: tuple[Tensor, ...]) -> tuple[Callable | None, float, float, str]:
    """torch.compile(learned_plain) for this batch: (fn, forward compile s, backward compile s, error)."""
    try:
        import torch._dynamo  # noqa: F401
        fn = torch.compile(learned_plain, dynamic=False)
        started = time.perf_counter()
        with torch.inference_mode():
            fn(*inputs)
        forward_s = time.perf_counter() - started
        leaves = [t.detach().clone().requires_grad_(True) for t in inputs]
        started = time.perf_counter()
        torch.autograd.grad(fn(*leaves).sum(), leaves)
        backward_s = time.perf_counter() - started
        return fn, forward_s, backward_s, ""
    except Exception as error:  # compile needs a C++ toolchain; report and go on without it
        return None, math.nan, math.nan, f"{type(error).__name__}: {str(error)[:200]}"


@dataclass
class Measured:
    batch: int
    backward: bool
    name: str
    family: str
    seconds: float
    spread: float
    cells: int
    flops: float
    diff: float
    relative: float
    exact: bool


IN_CONTEXT = ("learned: ncactl run_env_step, per NCA step", "learned: run_env_step + fast_nca, per NCA step")


def run(spec: NCASpec, *, reps: int = 5, chunk_s: float = 0.04, use_compile: bool = True,
        log: Callable[[str], None] = print) -> tuple[list[Measured], dict]:
    """Measure every candidate at every batch size, forward and forward+backward.

    Returns:
        (every measurement, info: compile times, background load).
    """
    generator = torch.Generator().manual_seed(0)
    learned = random_params(spec.model_copy(update={"perception": "learned"}), generator)
    sobel = random_params(spec.model_copy(update={"perception": "sobel"}), generator)
    cells_per_lattice = spec.height * spec.width
    written = learned["update_w"].shape[0]
    core_flops = flops_per_cell(layers_of("learned", spec.channels, spec.perception_width, spec.hidden_width,
                                          written), False)
    measured: list[Measured] = []
    info: dict = {"compile": {}}
    with LoadMonitor() as load:
        for batch in BATCHES:
            x = torch.rand(batch, spec.channels, spec.height, spec.width, generator=generator) * 2 - 1
            compiled = None
            if use_compile and batch in COMPILE_BATCHES:
                inputs = (x, learned["perceive_w"], learned["perceive_b"], learned["hidden_w"][:, :, None, None],
                          learned["hidden_b"], learned["update_w"][:, :, None, None], learned["update_b"])
                compiled, fwd_s, bwd_s, error = compile_candidate(batch, inputs)
                info["compile"][batch] = {"forward_s": fwd_s, "backward_s": bwd_s, "error": error}
                log(f"  torch.compile at batch {batch}: forward graph {fwd_s:.1f} s, backward graph {bwd_s:.1f} s"
                    + (f" ({error})" if error else ""))
            cands = {c.name: c for c in candidates(spec, x, learned, sobel, compiled)}
            refs = {"sobel": cands["sobel: ncactl (naive reference)"],
                    "learned": cands["learned: ncactl training path (reference)"]}
            for backward in (False, True):
                probe = torch.rand(batch, written, spec.height, spec.width, generator=generator)
                checks = {c.name: max_abs_diff(c, refs[c.family], backward, probe) for c in cands.values()}
                calls = {c.name: timed_call(c, backward, probe) for c in cands.values()}
                if not backward:
                    as_is, fast, diff, relative = step_in_context(spec, batch, generator)
                    calls[IN_CONTEXT[0]], calls[IN_CONTEXT[1]] = as_is, fast
                    checks[IN_CONTEXT[0]], checks[IN_CONTEXT[1]] = (0.0, 0.0), (diff, relative)
                    ref = refs["learned"]

                    def no_grad_call(c=ref):
                        with torch.no_grad():
                            return c.fn(*c.inputs)
                    calls["learned: ncactl training path, no_grad"] = no_grad_call
                    checks["learned: ncactl training path, no_grad"] = (0.0, 0.0)
                timings = interleaved(calls, reps=reps, chunk_s=chunk_s)
                for name, timing in timings.items():
                    diff, relative = checks[name]
                    if name in IN_CONTEXT:
                        seconds = timing.median / spec.steps
                        flops = batch * cells_per_lattice * core_flops * (spec.steps - 1) / spec.steps
                    else:
                        layers = cands[name].layers if name in cands else refs["learned"].layers
                        seconds = timing.median
                        flops = batch * cells_per_lattice * flops_per_cell(layers, backward)
                    family = "learned" if name.startswith("learned") else "sobel"
                    measured.append(Measured(batch, backward, name, family, seconds, timing.spread,
                                             batch * cells_per_lattice, flops, diff, relative,
                                             is_exact(diff, relative)))
    info["other_cores_busy"] = load.other_cores
    info["wall_s"] = load.wall_s
    return measured, info


def candidate_rows(measured: list[Measured], peak_gflops: float) -> list[Result]:
    """One JSON entry per candidate measurement (reference = the naive sobel step)."""
    naive = {(m.batch, m.backward): m for m in measured if m.name.startswith("sobel: ncactl")}
    rows = []
    for m in measured:
        ref = naive[(m.batch, m.backward)]
        mode = "fwdbwd" if m.backward else "fwd"
        rate, ref_rate = m.cells / m.seconds / 1e6, ref.cells / ref.seconds / 1e6
        rows.append(Result(f"nca/{mode}/b{m.batch}/{m.name}", rate, "Mcell/s", ref_rate,
                           note="candidate; reference = naive sobel (ncactl perception='sobel')",
                           extra={"gflops": m.flops / m.seconds / 1e9,
                                  "peak_fraction": m.flops / m.seconds / 1e9 / peak_gflops,
                                  "max_abs_diff": m.diff, "max_rel_diff": m.relative, "exact": m.exact,
                                  "spread": m.spread, "us_per_call": m.seconds * 1e6}))
    return rows


def best(measured: list[Measured], batch: int, backward: bool, family: str) -> Measured:
    """Fastest exact candidate of a family (the in-context row excluded: it is a different unit)."""
    pool = [m for m in measured if m.batch == batch and m.backward == backward and m.family == family
            and m.exact and m.name not in IN_CONTEXT and "no_grad" not in m.name]
    return min(pool, key=lambda m: m.seconds / m.cells)


def summary_rows(measured: list[Measured], peak_gflops: float) -> list[Result]:
    """The goal rows: best exact candidates against the naive reference and against the peak."""
    rows = []
    naive = {(m.batch, m.backward): m for m in measured if m.name.startswith("sobel: ncactl")}
    for backward in (False, True):
        mode = "fwdbwd" if backward else "fwd"
        for batch in BATCHES:
            ref = naive[(batch, backward)]
            ref_rate = ref.cells / ref.seconds / 1e6
            for family in ("learned", "sobel"):
                b = best(measured, batch, backward, family)
                rate = b.cells / b.seconds / 1e6
                rows.append(Result(f"nca_{mode}_b{batch}_{family}_best_vs_naive", rate, "Mcell/s", ref_rate,
                                   goal=None if backward else 5.0, note=f"best exact: {b.name}",
                                   extra={"best": b.name, "gflops": b.flops / b.seconds / 1e9}))
            for family in ("learned", "sobel"):
                b = best(measured, batch, backward, family)
                gf = b.flops / b.seconds / 1e9
                goal = 0.25 if (not backward and batch >= 256) else None
                rows.append(Result(f"nca_{mode}_b{batch}_{family}_peak_fraction", gf, "GFLOP/s", peak_gflops,
                                   goal=goal, note=f"best exact: {b.name}", extra={"best": b.name}))
    return rows


def training_path_rows(measured: list[Measured], peak_gflops: float) -> list[Result]:
    """The path training uses (ncactl's update_delta on run_steps's layout) at the largest batch
    against the matmul peak; fwd+bwd is the learning step's, with its goal."""
    rows = []
    batch = max(BATCHES)
    for backward in (False, True):
        m = next(m for m in measured if m.batch == batch and m.backward == backward
                 and m.name == "learned: ncactl training path (reference)")
        gf = m.flops / m.seconds / 1e9
        mode = "fwdbwd" if backward else "fwd"
        rows.append(Result(f"nca_{mode}_b{batch}_peak_fraction", gf, "GFLOP/s", peak_gflops,
                           goal=0.5 if backward else None, note=f"the training path: {m.name}"))
    return rows


def candidate_table(measured: list[Measured], peak_gflops: float) -> str:
    """Every candidate: us/call, Mcell/s, GFLOP/s, % of peak, x naive, max |diff|, exact."""
    naive = {(m.batch, m.backward): m for m in measured if m.name.startswith("sobel: ncactl")}
    lines = [f"{'mode':6s} {'B':>4s}  {'candidate':45s} {'us/call':>9s} {'Mcell/s':>8s} {'GFLOP/s':>8s} "
             f"{'%peak':>6s} {'x naive':>8s} {'spread':>7s} {'diff abs/rel':>13s} exact"]
    for m in measured:
        ref = naive[(m.batch, m.backward)]
        gf = m.flops / m.seconds / 1e9
        speed = (ref.seconds / ref.cells) / (m.seconds / m.cells)
        diff = f"{m.diff:.1e}/{m.relative:.0e}"
        lines.append(f"{'fwdbwd' if m.backward else 'fwd':6s} {m.batch:4d}  {m.name:45s} {m.seconds * 1e6:9.1f} "
                     f"{m.cells / m.seconds / 1e6:8.2f} {gf:8.1f} {100 * gf / peak_gflops:5.1f}% {speed:8.2f} "
                     f"{100 * m.spread:6.0f}% {diff:>13s} {'yes' if m.exact else 'NO'}")
    return "\n".join(lines)
