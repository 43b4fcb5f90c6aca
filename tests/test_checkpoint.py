"""Mid-run DDQN checkpoints: a run killed after a checkpoint and resumed ends with the bytes of an
uninterrupted one (ncactl.checkpoint)."""

from __future__ import annotations

import io
import warnings

import numpy as np
import pytest
import torch
import yaml

from ncactl import protocol, records
from ncactl.burn_in import SlotHistory
from ncactl.checkpoint import Checkpoint, CheckpointMismatch, tensors_of
from ncactl.ddqn import train_ddqn
from ncactl.envs import EnvPool
from ncactl.machine import cpu_model
from ncactl.nca import build_nca
from ncactl.nstep import NStepAccumulator
from ncactl.protocol import expand, job_checkpoint
from ncactl.replay import ReplayMemory
from ncactl.specs import load_experiments
from ncactl.store import CheckpointFile, Store
from tests.test_protocol import TINY_FILE


class Killed(Exception):
    """Stands for the kill: raised from the log callback once the run reaches a step."""


def killing_log(sink: list, at: int):
    def log(step: int, values: dict[str, float]) -> None:
        if step == at and records.TRAIN_TD_LOSS in values:
            raise Killed
        sink.append((step, dict(values)))
    return log


def model_bytes(result: records.TrainingResult) -> bytes:
    """The two weight dicts serialised together, as model.pt holds them."""
    buffer = io.BytesIO()
    torch.save({"state": result.state, "best_state": result.best_state}, buffer)
    return buffer.getvalue()


def assert_same_result(a: records.TrainingResult, b: records.TrainingResult) -> None:
    assert a.curve_steps == b.curve_steps and a.curve_scores == b.curve_scores
    assert a.evals == b.evals and a.nonfinite_replaced == b.nonfinite_replaced
    for key in a.state:
        assert torch.equal(a.state[key], b.state[key]), key
        assert torch.equal(a.best_state[key], b.best_state[key]), key
    assert model_bytes(a) == model_bytes(b)


REGIMES = {
    "acting": {},
    "persistent": {"lattice_regime": "persistent", "next_lattice": "after"},
    "persistent + n-step": {"lattice_regime": "persistent", "n_step": 3},
    "persistent + burn-in": {"lattice_regime": "persistent", "next_lattice": "after", "burn_in": 3},
    "pool": {"lattice_regime": "pool"},
}


@pytest.mark.parametrize("ddqn", list(REGIMES.values()), ids=list(REGIMES))
def test_a_killed_and_resumed_run_gives_the_uninterrupted_bytes(make_spec, tmp_path, ddqn):
    spec = make_spec({"ddqn": {"steps": 9, **ddqn}})
    start = build_nca(spec, 0).snapshot()
    uninterrupted: list = []
    reference = train_ddqn(spec, 3, start, log=lambda s, v: uninterrupted.append((s, dict(v))))

    checkpoint = Checkpoint(CheckpointFile(tmp_path / "run.pt"), key="run-id", every_s=0.0)
    with pytest.raises(Killed):
        train_ddqn(spec, 3, start, log=killing_log([], at=6), checkpoint=checkpoint)
    assert checkpoint.file.path.exists()
    resumed_log: list = []
    resumed = train_ddqn(spec, 3, start, log=lambda s, v: resumed_log.append((s, dict(v))),
                         checkpoint=Checkpoint(CheckpointFile(checkpoint.file.path), key="run-id", every_s=0.0))
    (resume,) = resumed.resumed_from
    assert resume["step"] == 5 and resume["cpu"] == cpu_model()  # the kill came in step 6, before its checkpoint
    assert 0 < resume["wall_s"] < resumed.wall_s
    assert reference.resumed_from == []
    assert_same_result(reference, resumed)
    assert resumed_log == uninterrupted  # the records of steps 1-5 restored, then the rest


def test_best_weights_from_before_the_checkpoint_serialise_to_the_same_bytes(make_spec, tmp_path):
    """pickle writes a dict key once per string object: the restored best weights must reuse the
    policy's own names, or model.pt grows by a copy of every name."""
    spec = make_spec({"ddqn": {"steps": 12, "validate_every": 2}})
    start = build_nca(spec, 0).snapshot()
    reference = train_ddqn(spec, 0, start)
    best_step = reference.curve_steps[int(np.argmax(reference.curve_scores))]
    assert best_step < 11  # the precondition: the best point is restored, not recomputed
    with pytest.raises(Killed):
        train_ddqn(spec, 0, start, log=killing_log([], at=12), checkpoint=Checkpoint(CheckpointFile(tmp_path / "run.pt"), "id", 0.0))
    resumed = train_ddqn(spec, 0, start, checkpoint=Checkpoint(CheckpointFile(tmp_path / "run.pt"), "id", 0.0))
    assert resumed.resumed_from[0]["step"] == 11
    assert_same_result(reference, resumed)


def test_a_checkpoint_that_cannot_be_written_warns_and_the_training_goes_on(make_spec, tmp_path):
    spec = make_spec()
    start = build_nca(spec, 0).snapshot()
    (tmp_path / "file").write_text("a file where the checkpoint folder should be")
    checkpoint = Checkpoint(CheckpointFile(tmp_path / "file" / "run.pt"), "id", 0.0)
    with pytest.warns(RuntimeWarning, match="checkpoint not saved"):
        result = train_ddqn(spec, 0, start, checkpoint=checkpoint)
    assert_same_result(train_ddqn(spec, 0, start), result)


def test_the_checkpoint_keeps_its_facts_for_the_resumed_runs_record(make_spec, tmp_path):
    spec = make_spec()
    start = build_nca(spec, 0).snapshot()
    with pytest.raises(Killed):
        train_ddqn(spec, 0, start, log=killing_log([], at=4),
                   checkpoint=Checkpoint(CheckpointFile(tmp_path / "run.pt"), "id", 0.0, facts={"commit": "abc"}))
    resumed = train_ddqn(spec, 0, start, checkpoint=Checkpoint(CheckpointFile(tmp_path / "run.pt"), "id", 0.0, facts={"commit": "def"}))
    assert [(r["step"], r["commit"]) for r in resumed.resumed_from] == [(3, "abc")]


def test_a_checkpoint_of_another_format_is_ignored_with_a_warning(tmp_path):
    checkpoint = Checkpoint(CheckpointFile(tmp_path / "run.pt"), "id", 0.0)
    buffer = io.BytesIO()
    torch.save({"key": "id", "payload": {"step": 3}}, buffer)  # the first format had no field
    checkpoint.file.write(buffer.getvalue())
    with pytest.warns(RuntimeWarning, match="another format"):
        assert checkpoint.load() is None
    checkpoint.save({"step": 3})
    assert checkpoint.load() == {"step": 3}


def test_a_checkpoint_of_another_run_is_ignored(make_spec, tmp_path):
    spec = make_spec()
    start = build_nca(spec, 0).snapshot()
    with pytest.raises(Killed):
        train_ddqn(spec, 3, start, log=killing_log([], at=4), checkpoint=Checkpoint(CheckpointFile(tmp_path / "run.pt"), "old-id", 0.0))
    result = train_ddqn(spec, 3, start, checkpoint=Checkpoint(CheckpointFile(tmp_path / "run.pt"), "new-id", 0.0))
    assert result.resumed_from == []
    assert_same_result(train_ddqn(spec, 3, start), result)


def test_an_unreadable_checkpoint_is_ignored_and_a_finished_run_saves_none_at_its_end(make_spec, tmp_path):
    spec = make_spec()
    path = tmp_path / "run.pt"
    path.write_bytes(b"half a file")
    checkpoint = Checkpoint(CheckpointFile(path), "run-id", every_s=3600.0)  # never due: nothing written over it
    with pytest.warns(RuntimeWarning, match="unreadable"):
        assert checkpoint.load() is None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert train_ddqn(spec, 3, build_nca(spec, 0).snapshot(), checkpoint=checkpoint).resumed_from == []
    assert path.read_bytes() == b"half a file"
    checkpoint.discard()
    assert not path.exists()


def test_a_lunarlander_run_resumes_by_replaying_its_episodes(make_spec, tmp_path):
    spec = make_spec({"env": {"id": "LunarLander-v3", "max_steps": 60}, "nca": {"height": 8, "width": 8},
                      "ddqn": {"env_pool": 2, "steps": 7}})
    start = build_nca(spec, 0).snapshot()
    reference = train_ddqn(spec, 0, start)
    with pytest.raises(Killed):
        train_ddqn(spec, 0, start, log=killing_log([], at=5), checkpoint=Checkpoint(CheckpointFile(tmp_path / "run.pt"), "id", 0.0))
    resumed = train_ddqn(spec, 0, start, checkpoint=Checkpoint(CheckpointFile(tmp_path / "run.pt"), "id", 0.0))
    assert [r["step"] for r in resumed.resumed_from] == [4]
    assert_same_result(reference, resumed)


def test_a_live_env_pool_replays_its_episodes_and_refuses_a_state_it_cannot_reach():
    pool = EnvPool("LunarLander-v3", 2, 200, np.random.default_rng(2))
    actions = np.random.default_rng(3)
    for _ in range(80):
        slot, _ = pool.sample()
        pool.step(slot, int(actions.integers(4)))
    state = tensors_of(pool.state_dict())
    twin = EnvPool("LunarLander-v3", 2, 200, np.random.default_rng(7))
    twin.load_state_dict(state)
    for _ in range(40):
        (slot, obs), (twin_slot, twin_obs) = pool.sample(), twin.sample()
        assert slot == twin_slot and obs.tobytes() == twin_obs.tobytes()
        action = int(actions.integers(4))
        assert pool.step(slot, action)[0].tobytes() == twin.step(slot, action)[0].tobytes()
    state["obs"][0, 0] += 1.0
    with pytest.raises(ValueError, match="did not reach its saved state"):
        EnvPool("LunarLander-v3", 2, 200, np.random.default_rng(7)).load_state_dict(state)


def same_payload(a, b) -> bool:
    """Equal nested tuples of arrays and numbers (what the accumulator carries with a step)."""
    if isinstance(a, tuple):
        return isinstance(b, tuple) and len(a) == len(b) and all(same_payload(x, y) for x, y in zip(a, b, strict=True))
    return np.array_equal(a, b) if a is not None else b is None


def test_memory_accumulator_and_env_pool_round_trip_through_tensors():
    rng = np.random.default_rng(1)
    memory = ReplayMemory(4, 3, 5, 0.25, lattice_shape=(2, 3, 3), n_actions=2, burn_in=2)
    pending = NStepAccumulator(3, 0.9, 2)
    windows = SlotHistory(2, 2, 4)
    for i in range(11):  # early memory full, main ring wrapped
        lattice = rng.normal(size=(2, 3, 3)).astype(np.float32)
        outcomes = (rng.normal(size=(2, 4)).astype(np.float32), np.zeros(2, np.float32), np.ones(2, np.float32))
        window = windows.window(i % 2, lattice, rng.normal(size=4).astype(np.float32))
        memory.add(rng.normal(size=4), i % 2, -1.0 * i, rng.normal(size=4), i % 3 == 0, lattice, outcomes, 0.5,
                   window[1])
        pending.push(i % 2, rng.normal(size=4).astype(np.float32), 1, 0.0, rng.normal(size=4), False, False,
                     window, outcomes)
    copy_memory = ReplayMemory(4, 3, 5, 0.25, lattice_shape=(2, 3, 3), n_actions=2, burn_in=2)
    copy_memory.load_state_dict(tensors_of(memory.state_dict()))
    copy_windows = SlotHistory(2, 2, 4)
    copy_windows.load_state_dict(tensors_of(windows.state_dict()))
    probe = (rng.normal(size=(2, 3, 3)).astype(np.float32), np.ones(4, np.float32))
    (start, (seen, count)), (twin_start, (twin_seen, twin_count)) = windows.window(1, *probe), copy_windows.window(1, *probe)
    assert count == twin_count == 2 and np.array_equal(start, twin_start) and np.array_equal(seen, twin_seen)
    for name in ("obs", "next_obs", "action", "reward", "done", "discount", "lattice", "history", "history_len"):
        assert np.array_equal(getattr(memory, name), getattr(copy_memory, name)), name
    assert all(np.array_equal(a, b) for a, b in zip(memory.outcomes, copy_memory.outcomes, strict=True))
    draw = np.random.default_rng(5)
    assert np.array_equal(memory.sample_index(6, np.random.default_rng(5)), copy_memory.sample_index(6, draw))
    copy_pending = NStepAccumulator(3, 0.9, 2)
    copy_pending.load_state_dict(tensors_of(pending.state_dict()))
    step = (np.ones(4, np.float32), 0, -1.0, np.ones(4), True, False)
    for a, b in zip(pending.push(0, *step), copy_pending.push(0, *step), strict=True):
        assert a.reward == b.reward and a.discount == b.discount and np.array_equal(a.obs, b.obs)
        assert same_payload(a.lattice, b.lattice)

    pool = EnvPool("CartPole-v1", 3, 20, np.random.default_rng(2))
    for _ in range(30):
        slot, _ = pool.sample()
        pool.step(slot, slot % 2)
    twin = EnvPool("CartPole-v1", 3, 20, np.random.default_rng(9))
    twin.load_state_dict(tensors_of(pool.state_dict()))
    for _ in range(30):
        (slot, obs), (twin_slot, twin_obs) = pool.sample(), twin.sample()
        assert slot == twin_slot and np.array_equal(obs, twin_obs)
        assert pool.step(slot, 1)[0].tobytes() == twin.step(slot, 1)[0].tobytes()


@pytest.mark.parametrize(("error", "kept"), [(OSError("disk full"), True), (records.TrainingDiverged("nan"), False),
                                             (CheckpointMismatch("replay"), False)])
def test_a_failed_job_keeps_its_checkpoint_unless_the_failure_would_repeat(tmp_path, monkeypatch, error, kept):
    experiments = load_experiments_from(tmp_path)
    (job,) = expand(experiments, ["table3"], scale="full", seed=0, variants=["implicit"])
    store = Store(tmp_path / "results")
    store.ensure_writable()
    checkpoint = job_checkpoint(job, store)
    checkpoint.file.path.parent.mkdir(parents=True)
    checkpoint.file.path.write_bytes(b"an earlier session's state")

    def failing(*args, **kwargs):
        raise error
    monkeypatch.setattr(protocol, "train_ddqn", failing)
    outcome = protocol.execute(job, store)
    assert outcome.status == "failed"
    assert checkpoint.file.path.exists() == kept


def load_experiments_from(folder):
    path = folder / "experiments.yaml"
    path.write_text(yaml.safe_dump(TINY_FILE))
    return load_experiments(path)
