"""Tests for ncactl.specs: experiments.yaml loading, resolution order, validation, hashing."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from ncactl.env_facts import ENV_INFO
from ncactl.nca import io_cells, parameter_count
from ncactl.specs import (
    DDQNSpec,
    ESSpec,
    Experiments,
    NCASpec,
    PretrainSpec,
    RunSpec,
    SpecError,
    deep_merge,
    flatten,
    load_experiments,
    spec_hash,
)

ROOT = Path(__file__).resolve().parents[1]

# A file shaped like the real one: defaults, variants, experiments with overrides, scales.
EXAMPLE = {
    "defaults": {"seeds": 10, "nca": {"height": 8, "width": 8}, "pretrain": {"method": "standard"},
                 "ddqn": {"steps": 3500, "batch": 32}},
    "variants": {
        "new": {},
        "old": {"nca": {"pre_process": False, "post_process": False}},
        "implicit": {"pretrain": {"method": "implicit"}},
        "es": {"control": "es", "pretrain": {"method": "explicit"}},
    },
    "experiments": {
        "table1": {"table": "I", "title": "old vs new", "variants": ["new", "old"]},
        "table3": {"table": "III", "variants": ["new", "implicit"], "overrides": {"ddqn": {"steps": 100}}},
        "lunar": {"variants": ["new", "es"], "overrides": {"env": {"id": "LunarLander-v3"}}},
    },
    "scales": {
        "smoke": {"seeds": 2, "ddqn": {"steps": 5}, "es": {"generations": 2},
                  "per_env": {"LunarLander-v3": {"ddqn": {"steps": 15}}}},
        "full": {},
    },
}


def write(tmp_path: Path, data, name: str = "experiments.yaml") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data, sort_keys=False))
    return path


def load(tmp_path: Path, data) -> Experiments:
    return load_experiments(write(tmp_path, data))


def with_(overrides: dict) -> dict:
    return deep_merge(EXAMPLE, overrides)


def error_of(tmp_path: Path, data) -> str:
    with pytest.raises(SpecError) as info:
        load(tmp_path, data)
    return str(info.value)


# ----------------------------------------------------------------------------- the real file

def test_experiments_file_loads_and_every_job_resolves(tmp_path):
    real = ROOT / "experiments.yaml"
    path = real if real.is_file() else write(tmp_path, EXAMPLE)
    experiments = load_experiments(path)
    assert experiments.names
    for scale in experiments.scale_names:
        for name in experiments.names:
            variants = experiments.entry(name).variants
            resolved = [experiments.resolve(name, v, scale) for v in variants]
            for variant, spec in zip(variants, resolved, strict=True):
                assert isinstance(spec, RunSpec)
                assert (spec.experiment, spec.variant) == (name, variant)
            assert len({spec_hash(s) for s in resolved}) == len(variants)
            counts = []
            for spec in resolved:  # every job can build its NCA and fill its learning batches
                info = ENV_INFO[spec.env.id]
                io_cells(spec.nca, info.obs_dim, info.n_actions)
                assert spec.ddqn.batch * spec.ddqn.lattices <= spec.ddqn.lattice_pool
                assert spec.ddqn.fresh_lattices <= spec.ddqn.batch * spec.ddqn.lattices
                if spec.arch != "mlp":  # the mlp is the loop's control row, not a compared architecture
                    counts.append(parameter_count(spec.nca, info.obs_dim))
            if not experiments.entry(name).baselines:  # a sensitivity screen may vary the capacity on purpose
                assert max(counts) <= 1.15 * min(counts), (name, scale, counts)  # variants compare fairly


# ----------------------------------------------------------------------------- resolution order

def test_resolution_order_defaults_experiment_variant_scale_per_env(tmp_path):
    layers = {
        "defaults": {"ddqn": {"steps": 10, "batch": 8}},
        "variants": {"v": {"ddqn": {"steps": 30}}, "plain": {}},
        "experiments": {
            "cart": {"variants": ["v", "plain"], "overrides": {"ddqn": {"steps": 20}}},
            "lunar": {"variants": ["v", "plain"],
                      "overrides": {"ddqn": {"steps": 20}, "env": {"id": "LunarLander-v3"}}},
            "bare": {"variants": ["plain"]},
        },
        "scales": {"s": {"ddqn": {"steps": 40}, "per_env": {"LunarLander-v3": {"ddqn": {"steps": 50}}}},
                   "t": {"seeds": 3}},
    }
    e = load(tmp_path, layers)
    assert e.resolve("bare", "plain", "t").ddqn.steps == 10  # defaults
    assert e.resolve("cart", "plain", "t").ddqn.steps == 20  # experiment over defaults
    assert e.resolve("cart", "v", "t").ddqn.steps == 30  # variant over experiment
    assert e.resolve("cart", "v", "s").ddqn.steps == 40  # scale over variant
    assert e.resolve("lunar", "v", "s").ddqn.steps == 50  # the scale's per_env block last
    assert e.resolve("lunar", "v", "t").ddqn.steps == 30  # per_env only in its own scale
    for name in ("bare", "cart", "lunar"):  # merged deeply: untouched siblings survive
        for variant in e.entry(name).variants:
            assert e.resolve(name, variant, "t").ddqn.batch == 8
    assert e.resolve("cart", "v", "t").seeds == 3


def test_no_scales_means_one_full_scale(tmp_path):
    data = {k: v for k, v in EXAMPLE.items() if k != "scales"}
    e = load(tmp_path, data)
    assert e.scale_names == ["full"]
    assert e.resolve("table1", "old").nca.pre_process is False


def test_resolved_specs_carry_the_variant(tmp_path):
    e = load(tmp_path, EXAMPLE)
    assert e.resolve("table1", "old", "full").arch == "old"
    assert e.resolve("table1", "new", "full").arch == "new"
    smoke = e.resolve("table3", "implicit", "smoke")
    assert (smoke.seeds, smoke.ddqn.steps, smoke.pretrain.method) == (2, 5, "implicit")
    assert e.resolve("lunar", "es", "smoke").ddqn.steps == 15
    assert e.resolve("lunar", "es", "smoke").control == "es"


# ----------------------------------------------------------------------------- bad input

@pytest.mark.parametrize(("where", "block", "field"), [
    ("defaults", {"nca": {"hieght": 5}}, "nca.hieght"),
    ("defaults", {"ddqn": {"gama": 0.9}}, "ddqn.gama"),
    ("defaults", {"colour": "red"}, "colour"),
    ("variants", {"old": {"nca": {"pre_proces": False}}}, "nca.pre_proces"),
    ("scales", {"smoke": {"pretrain": {"stepz": 3}}}, "pretrain.stepz"),
])
def test_unknown_key_names_the_field(tmp_path, where, block, field):
    message = error_of(tmp_path, with_({where: block}))
    assert field in message and "xtra" in message  # pydantic: "Extra inputs are not permitted"


def test_unknown_key_in_the_file_structure(tmp_path):
    assert "experimentz" in error_of(tmp_path, {**EXAMPLE, "experimentz": {}})
    bad = with_({"experiments": {"table1": {"overides": {}}}})
    assert "overides" in error_of(tmp_path, bad)


@pytest.mark.parametrize(("block", "field"), [
    ({"nca": {"height": "tall"}}, "nca.height"),
    ({"nca": {"pre_process": "maybe"}}, "nca.pre_process"),
    ({"nca": {"fire_rate": [0.5]}}, "nca.fire_rate"),
    ({"ddqn": {"steps": 2.5}}, "ddqn.steps"),
    ({"env": {"id": "Pong-v5"}}, "env.id"),
    ({"pretrain": {"method": "critical"}}, "pretrain.method"),
    ({"nca": 5}, "nca"),
])
def test_wrong_type_names_the_field(tmp_path, block, field):
    assert field in error_of(tmp_path, with_({"defaults": block}))


@pytest.mark.parametrize(("block", "field"), [
    ({"nca": {"fire_rate": 1.5}}, "nca.fire_rate"),
    ({"nca": {"fire_rate": 0.0}}, "nca.fire_rate"),
    ({"nca": {"height": 0}}, "nca.height"),
    ({"seeds": -1}, "seeds"),
    ({"ddqn": {"gamma": 1.01}}, "ddqn.gamma"),
    ({"ddqn": {"early_fraction": -0.1}}, "ddqn.early_fraction"),
    ({"pretrain": {"xi_floor": 1.0}}, "pretrain.xi_floor"),
    ({"nca": {"fire_rate": float("nan")}}, "nca.fire_rate"),
])
def test_out_of_range_names_the_field(tmp_path, block, field):
    message = error_of(tmp_path, with_({"defaults": block}))
    assert field in message
    assert "table1" in message  # and which experiment it broke


def test_cross_field_checks(tmp_path):
    assert "fresh_per_batch" in error_of(tmp_path, with_({"defaults": {"pretrain": {"batch": 2, "fresh_per_batch": 3}}}))
    assert "pool_size" in error_of(tmp_path, with_({"defaults": {"pretrain": {"batch": 64, "pool_size": 32}}}))
    assert "mu" in error_of(tmp_path, with_({"defaults": {"es": {"mu": 5}}}))


def test_a_bad_value_in_a_scale_is_reported_at_load(tmp_path):
    message = error_of(tmp_path, with_({"scales": {"smoke": {"nca": {"height": 1}}}}))
    assert "nca.height" in message and "smoke" in message


def test_unknown_experiment_variant_and_scale(tmp_path):
    e = load(tmp_path, EXAMPLE)
    with pytest.raises(SpecError, match="unknown experiment 'table9'"):
        e.entry("table9")
    with pytest.raises(SpecError, match="table9"):
        e.resolve("table9", "new")
    with pytest.raises(SpecError, match="no variant 'implicit'"):
        e.resolve("table1", "implicit")
    with pytest.raises(SpecError, match="unknown scale 'huge'"):
        e.resolve("table1", "new", "huge")


def test_experiment_naming_an_undefined_variant(tmp_path):
    message = error_of(tmp_path, with_({"experiments": {"table1": {"variants": ["new", "ancient"]}}}))
    assert "ancient" in message and "table1" in message


def test_experiment_without_variants(tmp_path):
    message = error_of(tmp_path, with_({"experiments": {"table1": {"variants": []}}}))
    assert "experiments.table1.variants" in message


@pytest.mark.parametrize("text", ["experiments: [unclosed\n", "defaults:\n  nca: {height: 8\n",
                                  "a: b: c\n", "experiments:\n\t- tab\n"])
def test_malformed_yaml(tmp_path, text):
    message = error_of(tmp_path, text)
    assert "malformed YAML" in message


@pytest.mark.parametrize("text", ["", "- a\n- b\n", "42\n", "defaults: {}\n"])
def test_not_an_experiments_mapping(tmp_path, text):
    with pytest.raises(SpecError):
        load(tmp_path, text)


def test_missing_file(tmp_path):
    with pytest.raises(SpecError, match="not found"):
        load_experiments(tmp_path / "nope.yaml")


# ----------------------------------------------------------------------------- deep_merge

def test_deep_merge_semantics():
    base = {"a": 1, "n": {"x": 1, "y": {"p": 1, "q": 2}}, "l": [1, 2], "s": {"k": 1}}
    override = {"n": {"y": {"q": 3}, "z": 4}, "l": [3], "a": {"now": "dict"}, "s": 5, "new": 6}
    merged = deep_merge(base, override)
    assert merged == {"a": {"now": "dict"}, "n": {"x": 1, "y": {"p": 1, "q": 3}, "z": 4},
                      "l": [3], "s": 5, "new": 6}
    assert base == {"a": 1, "n": {"x": 1, "y": {"p": 1, "q": 2}}, "l": [1, 2], "s": {"k": 1}}
    assert override["n"] == {"y": {"q": 3}, "z": 4}
    merged["n"]["y"]["p"] = 99
    merged["l"].append(7)
    assert base["n"]["y"]["p"] == 1 and override["l"] == [3]  # no aliasing either way
    assert deep_merge(base, {}) == base and deep_merge({}, base) == base


# ----------------------------------------------------------------------------- spec_hash, flatten

def test_spec_hash_is_stable_and_sensitive():
    spec = RunSpec()
    h = spec_hash(spec)
    assert len(h) == 16 and int(h, 16) >= 0
    assert spec_hash(RunSpec()) == h == spec_hash(spec.hash_payload())
    assert spec_hash({"a": 1, "b": {"c": 2, "d": 3}}) == spec_hash({"b": {"d": 3, "c": 2}, "a": 1})
    changed = [
        RunSpec.model_validate({"nca": {"fire_rate": 0.5000001}}),
        RunSpec.model_validate({"seeds": 9}),
        RunSpec.model_validate({"ddqn": {"lattices": 3}}),
        RunSpec.model_validate({"nca": {"post_process": False}}),
        RunSpec.model_validate({"variant": "x"}),
    ]
    hashes = {spec_hash(s) for s in changed}
    assert h not in hashes and len(hashes) == len(changed)
    assert spec_hash([1, 2]) != spec_hash([2, 1])


def test_an_added_field_at_its_default_leaves_every_content_hash_as_before_it_existed():
    from ncactl.store import pretrain_key, run_id, training_key

    spec = RunSpec.model_validate({"pretrain": {"method": "explicit"}})
    assert "explicit_task_weight" not in spec.hash_payload()["pretrain"]
    assert "explicit_task_weight" in spec.model_dump()["pretrain"]
    before = spec.model_dump(mode="json")
    for section, model in (("nca", NCASpec), ("pretrain", PretrainSpec), ("ddqn", DDQNSpec), ("es", ESSpec)):
        for name, field in model.model_fields.items():  # every field added since runs were stored
            if isinstance(field.json_schema_extra, dict) and field.json_schema_extra.get("added"):
                del before[section][name]
    assert spec.hash_payload() == before
    weighted = RunSpec.model_validate({"pretrain": {"method": "explicit", "explicit_task_weight": 5.0}})
    assert weighted.hash_payload()["pretrain"]["explicit_task_weight"] == 5.0
    for key in (run_id, training_key, pretrain_key):
        assert key(weighted, 0) != key(spec, 0), key.__name__
    with pytest.raises(ValidationError, match="explicit methods only"):
        RunSpec.model_validate({"pretrain": {"method": "implicit", "explicit_task_weight": 1.0}})


def test_the_q_readout_keys_control_training_but_not_pre_training():
    from ncactl.store import pretrain_key, training_key

    spec = RunSpec.model_validate({"pretrain": {"method": "implicit"}})
    for change in ({"q_scale": 1.0}, {"q_readout": "dueling"}, {"q_readout": "dueling", "advantage_scale": 2.0}):
        other = RunSpec.model_validate({"pretrain": {"method": "implicit"}, "nca": change})
        assert pretrain_key(other, 0) == pretrain_key(spec, 0), change
        assert training_key(other, 0) != training_key(spec, 0), change
    wider = RunSpec.model_validate({"pretrain": {"method": "implicit"}, "nca": {"channels": 10}})
    assert pretrain_key(wider, 0) != pretrain_key(spec, 0)


def test_spec_hash_known_value():
    """Pinned: a change here silently invalidates every cached pre-training."""
    assert spec_hash({"a": 1}) == "015abd7f5cc57a2d"


def test_flatten():
    flat = flatten(RunSpec())
    assert flat["nca.height"] == 8 and flat["ddqn.gamma"] == 0.95 and flat["seeds"] == 10
    assert not any(isinstance(v, dict) for v in flat.values())
    assert flatten({"a": {"b": {"c": 1}}, "d": 2}) == {"a.b.c": 1, "d": 2}


# ----------------------------------------------------------------------------- property tests

# (path, strategy of out-of-range values, strategy of in-range values)
FIELDS = {
    "nca.fire_rate": (st.one_of(st.floats(max_value=0.0, allow_nan=False), st.floats(min_value=1.0, exclude_min=True)),
                      st.floats(min_value=1e-6, max_value=1.0)),
    # in range: tall enough that LunarLander's 8 input and 4 output cells fit (the layout check)
    "nca.height": (st.integers(max_value=2), st.integers(min_value=10, max_value=64)),
    "seeds": (st.integers(max_value=0), st.integers(min_value=1, max_value=1000)),
    "ddqn.gamma": (st.one_of(st.floats(max_value=0.0, allow_nan=False), st.floats(min_value=1.0, exclude_min=True)),
                   st.floats(min_value=1e-6, max_value=1.0)),
    "ddqn.early_fraction": (st.one_of(st.floats(max_value=0.0, exclude_max=True, allow_nan=False),
                                      st.floats(min_value=1.0, exclude_min=True)),
                            st.floats(min_value=0.0, max_value=1.0)),
    "pretrain.xi_floor": (st.one_of(st.floats(max_value=0.0, allow_nan=False), st.floats(min_value=1.0)),
                          st.floats(min_value=1e-6, max_value=0.999)),
}


def nested(path: str, value) -> dict:
    *parents, leaf = path.split(".")
    block = {leaf: value}
    for parent in reversed(parents):
        block = {parent: block}
    return block


def load_text(data: dict) -> Experiments:
    with tempfile.TemporaryDirectory() as folder:
        return load(Path(folder), data)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), path=st.sampled_from(sorted(FIELDS)))
def test_random_out_of_range_values_give_spec_error(data, path):
    value = data.draw(FIELDS[path][0], label="value")
    with pytest.raises(SpecError) as info:
        load_text(with_({"defaults": nested(path, value)}))
    assert path in str(info.value)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), path=st.sampled_from(sorted(FIELDS)))
def test_random_in_range_values_resolve(data, path):
    value = data.draw(FIELDS[path][1], label="value")
    e = load_text(with_({"defaults": nested(path, value)}))
    spec = e.resolve("table1", "new", "full")
    got = spec
    for part in path.split("."):
        got = getattr(got, part)
    assert got == value


# ----------------------------------------------------------------------------- known gaps

@pytest.mark.parametrize("block", [{"ddqn": {"lr": float("inf")}}, {"nca": {"init_range": float("inf")}},
                                   {"nca": {"bound": float("inf")}}])
def test_infinite_values_are_rejected(tmp_path, block):
    error_of(tmp_path, with_({"defaults": block}))


def test_lattice_pool_smaller_than_a_learning_batch_is_a_spec_error(tmp_path):
    error_of(tmp_path, with_({"defaults": {"ddqn": {"batch": 32, "lattices": 2, "lattice_pool": 16}}}))


def test_lattice_too_small_for_the_env_is_a_spec_error(tmp_path):
    error_of(tmp_path, with_({"defaults": {"nca": {"height": 6, "width": 6}}}))  # 'lunar' needs 8 inputs + 4 outputs



@pytest.mark.parametrize(("where", "block"), [
    ("defaults", {"env": 5}),
    ("scales", {"smoke": {"per_env": ["LunarLander-v3"]}}),
    ("scales", {"smoke": {"per_env": {"LunarLander-v3": 5}}}),
])
def test_malformed_env_blocks_give_spec_error(tmp_path, where, block):
    error_of(tmp_path, with_({where: block}))


JUNK = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False), st.text(max_size=5),
                 st.lists(st.integers(), max_size=2), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(path=st.sampled_from(["nca.height", "nca.fire_rate", "nca.perception", "nca.pre_process", "seeds",
                             "ddqn.batch", "pretrain.method", "es.mu", "control", "nca"]),
       value=JUNK)
def test_any_value_resolves_or_gives_spec_error(path, value):
    """Whatever a user writes at a field, loading never fails with anything but SpecError."""
    try:
        load_text(with_({"defaults": nested(path, value)}))
    except SpecError as error:
        assert path.split(".")[0] in str(error)
