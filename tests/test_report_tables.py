"""Tables, writers and REPORT.md on small hand-built stores."""

import math
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from ncactl.report import paper_row, write_report
from ncactl.report.paper import PAPER_ROWS, paper_note
from ncactl.report.tables import TABLE_COLUMNS, experiment_table, to_latex, to_markdown, write_table

CARTPOLE, LUNAR = "CartPole-v1", "LunarLander-v3"


def _run(
    experiment,
    variant,
    seed,
    mean_score,
    propensity,
    success,
    *,
    status="done",
    arch="new",
    pretrain="standard",
    control="ddqn",
    env=CARTPOLE,
):
    return {
        "experiment": experiment,
        "variant": variant,
        "seed": seed,
        "status": status,
        "env": env,
        "arch": arch,
        "pretrain": pretrain,
        "control": control,
        "max_score": mean_score * 2,
        "mean_score": mean_score,
        "first_above_low": math.nan,
        "first_above_high": math.nan,
        "propensity": propensity,
        "success": success,
        "wall_s": 1.0,
    }


@pytest.fixture
def summaries():
    rows = [
        _run("t1", "old", 0, 10.0, True, False, arch="old"),
        _run("t1", "old", 1, 20.0, False, False, arch="old"),
        _run("t1", "old", 2, 60.0, True, True, arch="old"),
        _run("t1", "old", 3, 999.0, True, True, arch="old", status="failed"),
        _run("t1", "new", 0, 700.0, True, True),
        _run("t1", "new", 1, 800.0, True, False),
        _run("lunar", "es", 0, -50.0, True, False, pretrain="explicit", control="es", env=LUNAR),
        _run("other", "new", 0, 5.0, False, False),  # another experiment: must not leak in
    ]
    return pd.DataFrame(rows).sample(frac=1.0, random_state=0)  # stored order must not matter


def test_paper_rows():
    assert paper_row("old", "standard", "ddqn", CARTPOLE)["average"] == 52
    row = paper_row("new", "explicit", "es", CARTPOLE)
    assert (row["propensity"], row["success"], row["average"], row["std"]) == (100, 100, 1308, 399)
    assert paper_row("new", "implicit", "ddqn", CARTPOLE)["std"] == 42
    assert paper_row("new", "explicit", "ddqn", LUNAR) is None
    assert paper_row("new", "implicit", "es", CARTPOLE) is None
    assert len(PAPER_ROWS) == 7
    assert "200" in paper_note(LUNAR, "es") and paper_note(CARTPOLE, "es") is None
    paper_row("old", "standard", "ddqn", CARTPOLE)["average"] = 0  # a copy: table unchanged
    assert paper_row("old", "standard", "ddqn", CARTPOLE)["average"] == 52


def test_experiment_table_values(summaries):
    t = experiment_table(summaries, "t1", ["old", "new"])
    assert list(t.columns) == TABLE_COLUMNS
    assert list(t["variant"]) == ["old", "new"]
    old, new = t.iloc[0], t.iloc[1]
    assert old["runs"] == "3/4"  # the failed run is expected but not done
    assert old["propensity %"] == pytest.approx(200 / 3)
    assert old["success %"] == pytest.approx(100 / 3)
    assert old["average"] == pytest.approx(30.0)  # the failed run's 999 is excluded
    assert old["std"] == pytest.approx(math.sqrt(700.0))  # ddof=1: (400+100+900)/2
    assert old["IQM"] == pytest.approx(30.0)  # 3 runs: nothing trimmed
    assert old["CI low"] <= old["average"] <= old["CI high"]
    assert (old["paper propensity %"], old["paper success %"], old["paper average"], old["paper std"]) == (
        80,
        10,
        52,
        30,
    )
    assert new["runs"] == "2/2"
    assert (new["propensity %"], new["success %"], new["average"]) == (100.0, 50.0, 750.0)
    assert new["std"] == pytest.approx(math.sqrt(5000.0))
    assert (new["paper average"], new["paper std"]) == (750, 685)


def test_experiment_table_expected_empty_variant_and_no_paper(summaries):
    t = experiment_table(summaries, "t1", ["new", "ghost"], expected=10)
    assert list(t["runs"]) == ["2/10", "0/10"]
    ghost = t.iloc[1]
    assert all(np.isnan(ghost[c]) for c in TABLE_COLUMNS[2:])
    lunar = experiment_table(summaries, "lunar", ["es"]).iloc[0]
    assert lunar["average"] == -50.0 and np.isnan(lunar["std"])  # one run: std undefined
    assert lunar["CI low"] == lunar["CI high"] == -50.0
    assert np.isnan(lunar["paper average"])
    spec = {"ghost": {"arch": "new", "pretrain": "implicit", "control": "ddqn", "env": CARTPOLE}}
    with_spec = experiment_table(summaries, "t1", ["ghost"], specs=spec).iloc[0]
    assert with_spec["paper average"] == 1198
    assert len(experiment_table(None, "t1", [])) == 0


def test_experiment_table_is_reproducible(summaries):
    a = experiment_table(summaries, "t1", ["old", "new"])
    b = experiment_table(summaries.iloc[::-1], "t1", ["old", "new"])
    pd.testing.assert_frame_equal(a, b)


EXPECTED_MD = """\
| variant | runs | propensity % | success % | average | std | IQM | CI low | CI high | paper propensity % | paper success % | paper average | paper std |
|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|
| old | 3/4 | 67 | 33 | 30.0 | 26.5 | 30.0 | 10.0 | 60.0 | 80 | 10 | 52 | 30 |
| new | 2/2 | 100 | 50 | 750.0 | 70.7 | 750.0 | 700.0 | 800.0 | 90 | 90 | 750 | 685 |
| ghost | 0/0 | - | - | - | - | - | - | - | - | - | - | - |
"""


def test_markdown_text(summaries):
    # Bootstrap bounds are exact here: with 3 runs, "all 10" has probability 1/27 > 2.5%.
    t = experiment_table(summaries, "t1", ["old", "new", "ghost"])
    assert to_markdown(t) == EXPECTED_MD


def test_latex_and_csv(summaries, tmp_path):
    t = experiment_table(summaries, "t1", ["old", "new"])
    paths = write_table(t, tmp_path / "tables", "t1", caption="Old vs new 100% & more")
    assert sorted(paths) == ["csv", "md", "tex"]
    assert paths["md"].read_text() == to_markdown(t)
    tex = paths["tex"].read_text()
    assert "\\begin{tabular}{lrrrrrrrrrrrr}" in tex
    assert "propensity \\% & success \\%" in tex
    assert "\\caption{Old vs new 100\\% \\& more}" in tex
    assert "old & 3/4 & 67 & 33 & 30.0 & 26.5 & 30.0 & 10.0 & 60.0 & 80 & 10 & 52 & 30 \\\\" in tex
    assert to_latex(t).startswith("\\begin{tabular}")
    back = pd.read_csv(paths["csv"])
    assert list(back.columns) == TABLE_COLUMNS
    assert back.loc[0, "std"] == pytest.approx(math.sqrt(700.0), rel=1e-5)
    assert back.loc[1, "paper std"] == 685


def _store():
    summaries = pd.DataFrame(
        [
            _run("t1", "old", 0, 10.0, False, False, arch="old"),
            _run("t1", "old", 1, 30.0, True, False, arch="old"),
            _run("t1", "new", 0, 600.0, True, True),
            _run("t1", "new", 1, 0.0, False, False, status="failed"),
        ]
    )
    rng = np.random.default_rng(0)
    evals = pd.DataFrame(
        [
            {
                "experiment": "t1",
                "variant": v,
                "seed": s,
                "stage": "train",
                "step": step,
                "episode": ep,
                "env_seed": 1000 + ep,
                "score": float(rng.integers(9, 600)),
                "length": 1,
            }
            for v, seeds in (("old", (0, 1)), ("new", (0,)))
            for s in seeds
            for step in (0, 50, 100)
            for ep in range(2)
        ]
    )
    metrics = pd.DataFrame(
        [
            {
                "experiment": "t1",
                "variant": v,
                "seed": s,
                "stage": "pretrain",
                "step": step,
                "key": key,
                "value": val,
            }
            for v, s in (("old", 0), ("old", 1), ("new", 0))
            for step in range(5)
            for key, val in (("pretrain/loss", 1.0 / (step + 1)), ("pretrain/xi", 0.5 + step))
        ]
    )
    lattices = pd.DataFrame(
        [
            {
                "experiment": "t1",
                "variant": "new",
                "seed": s,
                "label": label,
                "channel": c,
                "row": r,
                "col": q,
                "value": float(np.sin(r + q * c + s)),
            }
            for s, label in ((0, "good"), (1, "bad"))
            for c in range(4)
            for r in range(5)
            for q in range(5)
        ]
    )
    experiments = {
        "t1": {"table": "I", "title": "Old vs new architecture", "variants": ["old", "new"], "seeds": 2},
        "t3": {"table": "III", "title": "Standard vs implicit", "variants": ["standard", "implicit"]},
    }
    return dict(summaries=summaries, evals=evals, metrics=metrics, lattices=lattices, experiments=experiments)


def test_write_report_files_and_missing_experiment(tmp_path):
    extra = tmp_path / "ising_xi.png"
    extra.write_bytes(b"\x89PNG fake")
    report = write_report(
        tmp_path / "report",
        **_store(),
        extra_figures=[(extra, "Ising xi(T)")],
        missing=["t3/standard/seed=0"],
        notes="Scale: smoke.",
    )
    out = tmp_path / "report"
    assert report == out / "REPORT.md"
    for name in ("table_t1", "runs"):
        for ext in ("md", "csv", "tex"):
            assert (out / "tables" / f"{name}.{ext}").is_file()
    assert not (out / "tables" / "table_t3.md").exists()
    for png in ("curves_t1.png", "pretrain_loss.png", "pretrain_xi.png", "lattice_t1.png", "ising_xi.png"):
        assert (out / "figures" / png).stat().st_size > 0, png
    text = report.read_text()
    assert "Scale: smoke." in text
    assert "## Table I: Old vs new architecture" in text
    assert "No runs stored for experiment `t3` yet." in text
    assert "- `t3` (Table III)" in text  # listed under missing experiments
    assert "- t3/standard/seed=0" in text
    assert "- `t1` / `new` / seed 1" in text  # the failed run
    assert "`t1` / `new`: 1 of 2 runs stored." not in text  # both seeds are stored
    assert "| old | 2/2 | 50 | 0 | 20.0 (10.0-30.0) | 52 |" in text  # REPORT.md: the compact columns
    assert "| old | 2/2 | 50 | 0 | 20.0 | 14.1 |" in (out / "tables" / "table_t1.md").read_text()  # the file: all
    seeds = (out / "tables" / "seeds_t1.csv").read_text().splitlines()
    assert seeds[0].startswith("variant,seed,status") and len(seeds) == 1 + len(_store()["summaries"].query("experiment == 't1'"))
    assert text.index("## The thesis's claims, checked") < text.index("## Glossary") < text.index("## Table I")
    assert "![Ising xi(T)](figures/ising_xi.png)" in text
    assert "(figures/curves_t1.png)" in text and "(figures/lattice_t1.png)" in text


def test_write_report_is_deterministic(tmp_path):
    a = write_report(tmp_path / "a", **_store())
    b = write_report(tmp_path / "b", **_store())
    assert a.read_bytes() == b.read_bytes()
    for sub in ("tables", "figures"):
        names = sorted(p.name for p in (tmp_path / "a" / sub).iterdir())
        assert names == sorted(p.name for p in (tmp_path / "b" / sub).iterdir())
        for name in names:
            assert (tmp_path / "a" / sub / name).read_bytes() == (tmp_path / "b" / sub / name).read_bytes(), (
                name
            )


def test_a_rerender_drops_the_tables_and_figures_of_an_experiment_without_runs(tmp_path):
    store = _store()
    write_report(tmp_path, **store)
    assert (tmp_path / "tables" / "table_t1.md").is_file() and (tmp_path / "figures" / "curves_t1.png").is_file()
    (tmp_path / "figures" / "notes.txt").write_text("kept: not a kind of file the report writes")
    ising = tmp_path / "figures" / "ising.png"  # made by another command into figures/, shown as an extra figure
    ising.write_bytes(b"\x89PNG fake")
    store.update(summaries=store["summaries"].iloc[0:0], evals=None, metrics=None, lattices=None)
    write_report(tmp_path, **store, extra_figures=[(ising, "Ising")])
    assert not (tmp_path / "tables" / "table_t1.md").exists() and not (tmp_path / "figures" / "curves_t1.png").exists()
    assert (tmp_path / "figures" / "notes.txt").is_file() and ising.read_bytes() == b"\x89PNG fake"


def test_write_report_on_empty_store(tmp_path):
    experiments = {"t1": {"table": "I", "title": "Old vs new", "variants": ["old", "new"]}}
    report = write_report(tmp_path, summaries=None, evals=None, metrics=None, experiments=experiments)
    text = report.read_text()
    assert "No runs stored for experiment `t1` yet." in text
    assert "No pre-training metrics stored." in text
    assert list((tmp_path / "figures").iterdir()) == []


def test_write_report_without_evals(tmp_path):
    store = _store()
    store.update(evals=None, metrics=None, lattices=None)
    text = write_report(tmp_path, **store).read_text()
    assert "No validation points stored for experiment `t1`." in text
    assert (tmp_path / "tables" / "table_t1.csv").is_file()


def test_report_never_imports_torch():
    code = "import sys, ncactl.report; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_pretrain_table_on_a_hand_built_store() -> None:
    from ncactl.report.tables import pretrain_table

    frame = pd.DataFrame({
        "experiment": ["pre"] * 5, "variant": ["implicit", "implicit", "explicit", "explicit", "explicit"],
        "seed": [0, 1, 0, 1, 2], "status": ["done"] * 4 + ["failed"], "control": ["none"] * 5,
        "pretrain_loss": [0.1, 0.3, 0.5, 0.7, 9.0], "pretrain_xi": [1.0, 3.0, 2.0, 4.0, 99.0],
        "pretrain_succeeded": [False, True, True, True, False],
        "pretrain_reach_ok": [False, True, True, True, False], "pretrain_attempts": [None, None, 1, 3, 3],
    })
    table = pretrain_table(frame, "pre", ["implicit", "explicit"]).set_index("variant")
    assert table.loc["implicit", "runs"] == 2 and table.loc["explicit", "runs"] == 2  # failed run left out
    assert table.loc["implicit", "final loss"] == pytest.approx(0.2)
    assert table.loc["explicit", "final xi"] == pytest.approx(3.0)
    assert table.loc["explicit", "xi std"] == pytest.approx(2 ** 0.5)
    assert table.loc["implicit", "pretrain success %"] == 50.0 and table.loc["explicit", "pretrain success %"] == 100.0
    assert table.loc["implicit", "reach ok %"] == 50.0
    assert table.loc["explicit", "attempts"] == 2.0  # seeds 0 and 1: 1 and 3 attempts, both passed at last
    assert table.loc["explicit", "attempt failure %"] == pytest.approx(50.0)  # 2 of 4 attempts failed
    assert pd.isna(table.loc["implicit", "attempts"])  # ungated


def test_job_hours_count_a_copied_run_only_where_it_ran(tmp_path):
    store = _store()
    runs = store["summaries"].assign(wall_s=[3600.0, 1800.0, 7200.0, 360.0], reused=False)
    copy = runs.iloc[[2]].assign(experiment="t3", variant="standard", seed=0, reused=True)
    unknown = runs.iloc[[2]].assign(experiment="t5", variant="x", seed=0, wall_s=math.nan)
    store["summaries"] = pd.concat([runs, copy, unknown], ignore_index=True)
    store["experiments"] = {"t3": store["experiments"]["t3"], **store["experiments"],
                            "t4": {"table": "IV", "title": "no runs", "variants": ["a"]},
                            "t5": {"table": "V", "title": "unknown wall time", "variants": ["x"]}}
    write_report(tmp_path / "report", **store)
    table = pd.read_csv(tmp_path / "report" / "tables" / "runs.csv").set_index("experiment")
    hours = pd.to_numeric(table["job hours"], errors="coerce")
    assert hours["t1"] == pytest.approx(3.6)  # 1 + 0.5 + 2 + 0.1
    assert hours["t3"] == pytest.approx(0.0)  # listed first, but its run is a copy of t1's
    assert math.isnan(hours["t4"]) and math.isnan(hours["t5"])  # no runs; a run of unknown wall time
    assert math.isnan(hours["all"])
    assert "All current runs:" not in (tmp_path / "report" / "REPORT.md").read_text()  # an unknown wall time: no total
    assert table.loc["all", "done"] == 5 and table.loc["all", "variants"] == 2 + 2 + 1 + 1


def test_job_hours_count_the_first_copy_of_a_training_no_stored_run_trained(tmp_path):
    """Two copies of a training whose source is gone (rerun under another spec): its hours count
    once, in the first copy by experiment; a copy whose training is stored counts none."""
    store = _store()
    runs = store["summaries"].assign(wall_s=[3600.0, 1800.0, 7200.0, 360.0], reused=False,
                                     training_key=["k1", "k2", "k3", "k4"])
    orphans = runs.iloc[[0, 0]].assign(experiment=["t3", "t1"], variant="standard", seed=[5, 6], reused=True,
                                       training_key="gone", wall_s=900.0)
    copy = runs.iloc[[2]].assign(experiment="t3", variant="standard", seed=0, reused=True)
    store["summaries"] = pd.concat([runs, orphans, copy], ignore_index=True)
    write_report(tmp_path / "report", **store)
    hours = pd.to_numeric(pd.read_csv(tmp_path / "report" / "tables" / "runs.csv").set_index("experiment")["job hours"])
    assert hours["t1"] == pytest.approx(3.6 + 0.25)  # its own runs and the first orphan copy (t1 < t3)
    assert hours["t3"] == pytest.approx(0.0)
    assert hours["all"] == pytest.approx(3.85)
    report = (tmp_path / "report" / "REPORT.md").read_text()
    assert "All current runs: 3.9 job hours, about 1.9 machine hours on a 2-core machine" in report


def test_a_note_shared_by_several_variants_is_written_once_naming_them_all():
    from ncactl.report.document import _paper_notes
    runs = pd.DataFrame([_run("s", "mlp", 0, 900.0, True, True, arch="mlp"),
                         _run("s", "mlp-gamma0.95", 0, 300.0, True, False, arch="mlp"),
                         _run("s", "implicit", 0, 50.0, False, False)])
    notes = [line for line in _paper_notes(runs, ["mlp", "mlp-gamma0.95", "implicit"]) if line]
    assert notes == [f"- `mlp`, `mlp-gamma0.95`: {paper_note(CARTPOLE, 'ddqn', 'mlp')}."]


def test_variants_run_at_another_scale_are_shown_beside_this_reports_rows(tmp_path):
    store = _store()
    long_runs = pd.DataFrame([_run("t1", "old", s, score, True, score > 500, arch="old")
                              for s, score in enumerate([600.0, 1000.0])])
    text = write_report(tmp_path / "r", **store, other_scales={"long": long_runs}).read_text()
    section = text[text.index("## Other scales beside this one"):]
    assert "| old | (this report) | 2/2 | 50 | 0 | 20.0 (10.0-30.0) |" in section
    assert "| old | long | 2/2 | 100 | 100 | 800.0 (600.0-1000.0) |" in section
    assert "| new |" not in section.split("##")[1]  # run at this scale only: not repeated here
    assert (tmp_path / "r" / "tables" / "scales_t1.csv").is_file()
    assert "## Other scales" not in write_report(tmp_path / "plain", **store).read_text()
