"""The validation-curve figure's mean panel when variants train for different budgets."""

import numpy as np
import pandas as pd

from ncactl.report.figures import budget_fraction, validation_curves


def test_budget_fraction_keeps_steps_when_budgets_agree():
    steps = np.array([50.0, 100.0, 150.0])
    assert np.array_equal(budget_fraction(steps, budgets_differ=False), steps)


def test_budget_fraction_rescales_to_the_budget_when_budgets_differ():
    ddqn, es = np.array([50.0, 5250.0, 10500.0]), np.array([0.0, 75.0, 150.0])
    assert np.allclose(budget_fraction(ddqn, budgets_differ=True), [50 / 10500, 0.5, 1.0])
    assert np.allclose(budget_fraction(es, budgets_differ=True), [0.0, 0.5, 1.0])


def test_validation_curves_draws_variants_with_different_budgets(tmp_path):
    rows = [{"experiment": "ll", "variant": variant, "seed": seed, "stage": "control", "step": step,
             "episode": 0, "score": float(seed + step / last)}
            for variant, last in (("ddqn", 10500), ("es", 150))
            for seed in (0, 1) for step in np.linspace(0, last, 5)]
    path = validation_curves(pd.DataFrame(rows), "ll", ["ddqn", "es"], tmp_path / "curves.png")
    assert path is not None and path.stat().st_size > 0


def test_many_variants_wrap_into_rows_instead_of_one_wide_row(tmp_path):
    from matplotlib.image import imread

    def figure_shape(n_variants: int) -> tuple[int, int]:
        rows = [{"experiment": "s", "variant": f"v{k}", "seed": 0, "stage": "control", "step": step,
                 "episode": 0, "score": float(k + step)} for k in range(n_variants) for step in (0, 50, 100)]
        names = [f"v{k}" for k in range(n_variants)]
        return imread(validation_curves(pd.DataFrame(rows), "s", names, tmp_path / f"{n_variants}.png")).shape[:2]

    six, thirteen = figure_shape(6), figure_shape(13)
    assert thirteen[1] == six[1]  # as wide as one full row
    assert thirteen[0] > 2 * six[0] * 0.8  # three rows of panels instead
