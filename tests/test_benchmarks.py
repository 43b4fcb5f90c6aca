"""The benchmarks run (``make bench``): a tiny lattice through the validation benchmark, whose stand-in
environment must keep the interface ``evaluate.run_episodes`` reads (it once lacked ``terminated``)."""

from __future__ import annotations

from benchmarks import validation
from ncactl.specs import NCASpec


def test_the_validation_benchmark_runs_and_checks_batch_independence() -> None:
    spec = NCASpec(height=6, width=6, channels=6, perception_width=8, hidden_width=8, pre_process_width=4, steps=3)
    rows, info = validation.run(spec, episodes=2, max_steps=4, reps=1)
    assert [row.name for row in rows] == ["validation_batched_vs_sequential", "validation_vs_v020"]
    assert info["episode_0_bit_identical_alone"] is True
    assert all(row.value > 0 and row.reference > 0 for row in rows)
