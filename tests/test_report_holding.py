"""Which runs hold the success score at the end, and what the LunarLander sections say about it."""

import pandas as pd

from ncactl.report import write_report
from ncactl.report.holding import final_scores, holding_lines

LUNAR = "LunarLander-v3"


def _points(curves: dict[tuple[str, int], list[float]]) -> pd.DataFrame:
    """Validation points (variant, seed, step, score) of the given curves, one point per 50 steps."""
    return pd.DataFrame([{"variant": v, "seed": s, "step": 50 * (i + 1), "score": score}
                         for (v, s), curve in curves.items() for i, score in enumerate(curve)])


def test_final_score_is_the_mean_of_the_last_tenth_of_points():
    curve = [-300.0] * 18 + [190.0, 250.0]  # 20 points: the last tenth is the last two
    finals = final_scores(_points({("nca", 0): curve, ("nca", 1): [10.0, 20.0, 30.0]}))
    assert finals.to_dict("records") == [{"variant": "nca", "seed": 0, "final_score": 220.0},
                                         {"variant": "nca", "seed": 1, "final_score": 30.0}]  # at least one point


def test_final_score_follows_the_steps_not_the_row_order():
    points = _points({("nca", 0): [250.0] + [-100.0] * 9}).iloc[::-1]
    assert final_scores(points)["final_score"].tolist() == [-100.0]


def test_a_run_that_passes_once_does_not_hold():
    points = _points({("nca", 0): [300.0] + [-100.0] * 9, ("nca", 1): [-100.0] * 9 + [300.0],
                      ("nca", 2): [-100.0] * 4 + [300.0] + [-100.0] * 5, ("mlp", 0): [-100.0] * 9 + [300.0]})
    lines = holding_lines(points, ["nca", "mlp"], 200.0, controls=["mlp"])
    assert "`nca` 1 of 3, `mlp` 1 of 1." in lines[0]
    assert "the network, not the loop, is the limit" in lines[1]


def test_when_the_mlp_fails_too_the_loop_is_named_the_limit():
    points = _points({("nca", 0): [-100.0] * 10, ("mlp", 0): [250.0] * 10, ("mlp", 1): [-50.0] * 10,
                      ("mlp", 2): [-50.0] * 10})
    lines = holding_lines(points, ["nca", "mlp"], 200.0, controls=["mlp"])
    assert "`nca` 0 of 1, `mlp` 1 of 3." in lines[0]
    assert "the loop, not the network or its lattice, is the limit" in lines[1]


def test_no_limit_line_when_the_networks_hold_or_there_is_no_control():
    holding = _points({("nca", 0): [250.0] * 10, ("mlp", 0): [-50.0] * 10})
    assert len(holding_lines(holding, ["nca", "mlp"], 200.0, controls=["mlp"])) == 2  # the count and a blank
    failing = _points({("nca", 0): [-50.0] * 10})
    assert len(holding_lines(failing, ["nca"], 200.0)) == 2
    assert holding_lines(failing.iloc[0:0], ["nca"], 200.0) == []


def _lunar_store() -> dict:
    summaries = pd.DataFrame([
        {"experiment": "ll", "variant": v, "seed": s, "status": "done", "env": LUNAR, "arch": arch,
         "pretrain": "none" if arch == "mlp" else "explicit-target", "control": "ddqn", "mean_score": -100.0,
         "max_score": 250.0, "propensity": True, "success": True}
        for v, arch in (("nca", "new"), ("mlp", "mlp")) for s in (0, 1)])
    evals = pd.DataFrame([
        {"experiment": "ll", "variant": v, "seed": s, "stage": "validation", "step": 50 * (i + 1), "episode": 0,
         "score": 250.0 if (v == "mlp" and s == 0 and i >= 8) or i == 0 else -100.0}
        for v in ("nca", "mlp") for s in (0, 1) for i in range(10)])
    experiments = {"ll": {"table": "Fig. 19", "title": "LunarLander", "variants": ["nca", "mlp"], "seeds": 2}}
    return dict(summaries=summaries, evals=evals, metrics=None, experiments=experiments)


def test_the_lunarlander_section_counts_the_runs_that_hold(tmp_path):
    text = write_report(tmp_path, **_lunar_store(), validation_stage="validation").read_text()
    assert "`nca` 0 of 2, `mlp` 1 of 2." in text  # every run passed 200 once (success 100%); one holds
    assert "the network, not the loop, is the limit" in text
