"""The claims table (issue 24): each verdict rule on hand-built runs, where it can go each way."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ncactl.report.claims import CLAIMS, Claim, beside_first, claims_table
from ncactl.report.stats import difference_ci
from ncactl.specs import load_experiments
from ncactl.store import training_key

EXPERIMENTS = Path(__file__).parents[1] / "experiments.yaml"


def runs(experiment: str, scores: dict[str, list[float]], **columns: dict[str, list]) -> pd.DataFrame:
    rows = []
    for variant, values in scores.items():
        for seed, value in enumerate(values):
            row = {"experiment": experiment, "variant": variant, "seed": seed, "status": "done",
                   "mean_score": value, "max_score": value, "success": value >= 500, "env": "CartPole-v1"}
            for name, per_variant in columns.items():
                row[name] = per_variant[variant][seed]
            rows.append(row)
    return pd.DataFrame(rows)


BEATS = (Claim("a beats b", "Table X", "tx", "greater", "a", "b", "2 vs 1"),)


@pytest.mark.parametrize("a, b, verdict", [
    ([900, 950, 1000, 1050], [100, 120, 140, 160], "replicates"),
    ([100, 120, 140, 160], [900, 950, 1000, 1050], "does not"),
    ([100, 900, 200, 800], [500, 400, 600, 450], "inconclusive"),
    ([900], [100, 120], "not run"),
])
def test_a_beats_b_follows_the_interval_of_the_difference(a, b, verdict) -> None:
    table = claims_table(runs("tx", {"a": a, "b": b}), claims=BEATS)
    assert table["verdict"].tolist() == [verdict]
    assert table["source"].iloc[0] == "Table X (`tx`)"


def test_failed_runs_and_other_experiments_do_not_count() -> None:
    frame = runs("tx", {"a": [900, 950, 1000], "b": [100, 120, 140]})
    frame.loc[frame["variant"] == "a", "status"] = "failed"
    other = runs("ty", {"a": [900, 950], "b": [100, 120]})
    assert claims_table(pd.concat([frame, other]), claims=BEATS)["verdict"].tolist() == ["not run"]


def test_failed_runs_of_a_compared_variant_are_named_with_why() -> None:
    frame = runs("tx", {"a": [900, 950, 1000], "b": [100, 120, 140]})
    frame["reason"] = ""
    frame.loc[frame["variant"] == "a", ["status", "reason"]] = ["failed", "PretrainingFailed: no pre-training attempt of 3 passed"]
    frame.loc[2, "status"] = "done"
    frame.loc[(frame["variant"] == "b") & (frame["seed"] == 0), ["status", "reason"]] = ["failed", "TrainingDiverged: loss nan"]
    [ours] = claims_table(frame, claims=BEATS)["ours (95% CI)"].tolist()
    assert ours == ("1 and 2 done runs (a: 2 failed, no pre-training attempt passed the success test; "
                    "b: 1 failed, TrainingDiverged)")
    assert "failed" not in claims_table(runs("tx", {"a": [1, 2], "b": [3, 4]}), claims=BEATS)["ours (95% CI)"].iloc[0]
    frame.loc[1, "reason"] = "TrainingDiverged: loss inf"  # a's two failures, two causes
    [mixed] = claims_table(frame, claims=BEATS)["ours (95% CI)"].tolist()
    assert "(a: 1 failed, no pre-training attempt passed the success test; 1 failed, TrainingDiverged; b:" in mixed


def test_the_difference_interval_holds_the_difference_and_is_seeded() -> None:
    a, b = np.array([900.0, 950, 1000, 1050]), np.array([100.0, 120, 140, 160])
    diff, low, high = difference_ci(a, b, 2000, 0)
    assert diff == pytest.approx(845) and low < diff < high
    assert difference_ci(a, b, 2000, 0) == (diff, low, high)


SIMILAR = (Claim("es as good as ddqn", "Table V", "t5", "similar", "es", "ddqn"),)


@pytest.mark.parametrize("es, ddqn, verdict", [
    ([1000, 1200, 900, 1100], [1050, 1150, 950, 1000], "replicates"),
    ([100, 120, 140, 160], [1050, 1150, 950, 1000], "does not"),
    ([100, 120, 140, 160], [110, 130, 120, 150], "inconclusive"),  # equal, but neither learns
])
def test_a_viable_alternative_needs_an_equal_average_and_success(es, ddqn, verdict) -> None:
    assert claims_table(runs("t5", {"es": es, "ddqn": ddqn}), claims=SIMILAR)["verdict"].tolist() == [verdict]


RELIABLE = (Claim("explicit fails, implicit never", "Sec. V", "pt", "reliability", "explicit", "implicit"),)


@pytest.mark.parametrize("explicit, implicit, verdict", [
    ([True, False, False], [True, True, True], "replicates"),
    ([True, True, True], [True, False, True], "does not"),
    ([True, False, False], [True, False, True], "inconclusive"),
])
def test_prone_to_failure_compares_success_test_rates(explicit, implicit, verdict) -> None:
    frame = runs("pt", {"explicit": [0, 0, 0], "implicit": [0, 0, 0]},
                 pretrain_succeeded={"explicit": explicit, "implicit": implicit})
    assert claims_table(frame, claims=RELIABLE)["verdict"].tolist() == [verdict]


def test_never_reaches_counts_runs_at_the_environments_success_score() -> None:
    never = (Claim("never 200", "Fig. 19", "ll", "never", "ddqn"),)
    below = runs("ll", {"ddqn": [150, 199]}).assign(env="LunarLander-v3")
    assert claims_table(below, claims=never)["verdict"].tolist() == ["replicates"]
    above = runs("ll", {"ddqn": [150, 218]}).assign(env="LunarLander-v3")
    table = claims_table(above, claims=never)
    assert table["verdict"].tolist() == ["does not"] and "1 of 2 runs reached 200" in table["ours (95% CI)"].iloc[0]


CHANGED = (Claim("a beats b", "Table X", "tx", "greater", "a", "b", "2 vs 1", changed="the loop"),
           Claim("c beats d", "Table Y", "ty", "greater", "c", "d", "2 vs 1", changed="the gate"))


def test_the_first_reproduction_stands_beside_and_a_changed_verdict_says_what_changed() -> None:
    now = pd.concat([runs("tx", {"a": [900, 950, 1000, 1050], "b": [100, 120, 140, 160]}),
                     runs("ty", {"c": [900], "d": [100, 120]})])
    first = pd.DataFrame({"claim": ["a beats b", "c beats d"], "verdict": ["does not", "replicates"],
                          "ours (95% CI)": ["10 vs 90 (4 and 4 runs): difference -80 (-90 to -70)", "9 vs 1 (...)"],
                          "code_version": "0.2.0", "commit": "abc", "runs": 16})
    table = beside_first(claims_table(now, claims=CHANGED), first, claims=CHANGED)
    assert table.columns.tolist() == ["claim", "thesis", "ours (95% CI)", "verdict", "first reproduction (0.2.0)",
                                      "why they differ", "source"]
    assert table["first reproduction (0.2.0)"].tolist() == ["does not: 10 vs 90", "replicates: 9 vs 1"]
    # the first claim replicates now and did not then: the change is named; the second is not run now
    assert table["why they differ"].tolist() == ["the loop", ""]


def test_the_same_verdict_needs_no_reason() -> None:
    now = runs("tx", {"a": [900, 950, 1000, 1050], "b": [100, 120, 140, 160]})
    first = pd.DataFrame({"claim": ["a beats b"], "verdict": ["replicates"], "ours (95% CI)": ["9 vs 1"],
                          "code_version": "0.2.0", "commit": "abc", "runs": 8})
    assert beside_first(claims_table(now, claims=CHANGED[:1]), first, claims=CHANGED[:1])["why they differ"].tolist() == [""]


def test_a_claim_the_first_reproduction_did_not_have_shows_a_dash() -> None:
    now = runs("tx", {"a": [900, 950, 1000, 1050], "b": [100, 120, 140, 160]})
    first = pd.DataFrame({"claim": ["another claim"], "verdict": ["replicates"], "ours (95% CI)": ["9 vs 1"],
                          "code_version": "0.2.0", "commit": "abc", "runs": 8})
    table = beside_first(claims_table(now, claims=CHANGED[:1]), first, claims=CHANGED[:1])
    assert table["first reproduction (0.2.0)"].tolist() == ["-"] and table["why they differ"].tolist() == [""]


@pytest.fixture(scope="module")
def experiments():
    return load_experiments(EXPERIMENTS)


def test_every_claim_names_variants_its_experiment_runs(experiments) -> None:
    for claim in CLAIMS:
        variants = experiments.entry(claim.experiment).variants
        assert {claim.a, claim.b} - {""} <= set(variants), claim.text


@pytest.mark.parametrize("row, source", [
    (("table4", "explicit-target"), ("table5", "ddqn-explicit-target")),
    (("lunarlander-large", "ddqn-explicit-target-10x10"), ("lunarlander", "ddqn-explicit-target")),
    (("lunarlander-large", "ddqn-explicit-target-steps32"), ("lunarlander-large-sweep", "ddqn-explicit-target-steps32")),
    (("lunarlander-large", "mlp"), ("lunarlander-large-sweep", "mlp")),
])
def test_a_claims_row_that_repeats_another_experiments_row_is_its_training(experiments, row, source) -> None:
    assert training_key(experiments.resolve(*row, "full"), 0) == training_key(experiments.resolve(*source, "full"), 0)
