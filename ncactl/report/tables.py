"""One results table per experiment (docs/method.md section 7) and its Markdown, CSV and LaTeX files.

Every metric is over the runs whose status is "done"; failed runs only count in ``runs``.
The writers are small and dependency-free (no tabulate, no jinja2) so output is byte-stable.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from ncactl.env_facts import CARTPOLE, ENV_INFO, LUNARLANDER
from ncactl.report.paper import paper_row
from ncactl.report.stats import bootstrap_ci, iqm, percent
from ncactl.report.written import wrote

__all__ = [
    "TABLE_COLUMNS",
    "compact_table",
    "seeds_table",
    "GLOSSARY",
    "experiment_table",
    "format_cell",
    "to_latex",
    "to_markdown",
    "write_table",
]

TABLE_COLUMNS = [
    "variant",
    "runs",
    "propensity %",
    "success %",
    "average",
    "std",
    "IQM",
    "CI low",
    "CI high",
    "paper propensity %",
    "paper success %",
    "paper average",
    "paper std",
]

# Display format per column (Markdown / LaTeX); CSV keeps full values.
_FORMATS = {
    "job hours": "{:.2f}",
    "final loss": "{:.4f}",
    "final xi": "{:.2f}",
    "xi std": "{:.2f}",
    "pretrain success %": "{:.0f}",
    "xi ok %": "{:.0f}",
    "decay ok %": "{:.0f}",
    "variance ok %": "{:.0f}",
    "reach ok %": "{:.0f}",
    "attempts": "{:.2f}",
    "attempt failure %": "{:.0f}",
    "propensity %": "{:.0f}",
    "success %": "{:.0f}",
    "average": "{:.1f}",
    "std": "{:.1f}",
    "IQM": "{:.1f}",
    "CI low": "{:.1f}",
    "CI high": "{:.1f}",
    "paper propensity %": "{:.0f}",
    "paper success %": "{:.0f}",
    "paper average": "{:.0f}",
    "thesis average": "{:.0f}",
    "paper std": "{:.0f}",
}

_CARTPOLE, _LUNAR = ENV_INFO[CARTPOLE], ENV_INFO[LUNARLANDER]
GLOSSARY = (
    "**runs**: done / expected. Every metric is over done runs only; failed runs are listed at the end.",
    f"**propensity %**: runs whose validation score ever exceeded {_CARTPOLE.success_low:g} (LunarLander "
    f"{_LUNAR.success_low:g}); **success %**: runs that exceeded {_CARTPOLE.success_high:g} (LunarLander: held "
    f"above {_LUNAR.success_high:g}).",
    "**average**: each run's mean validation score over its whole training curve (its curve mean), averaged over "
    "runs; **std**: the sample standard deviation (ddof=1) of the curve means; **IQM**: their interquartile mean; "
    "**95% CI** (CI low / high): the percentile bootstrap interval of the average, runs resampled "
    "({n_boot} resamples, seed {seed}).",
    "**thesis average** (and the paper columns of the files): the thesis's table, '-' where it gives no number.",
)
"""What the experiment tables' columns mean, one entry each (REPORT.md's glossary)."""

_SPEC_KEYS = ("arch", "pretrain", "control", "env")


def experiment_table(
    summaries: pd.DataFrame | None,
    experiment: str,
    variants: Sequence[str] | None = None,
    *,
    expected: int | Mapping[str, int] | None = None,
    specs: Mapping[str, Mapping[str, str]] | None = None,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> pd.DataFrame:
    """Summarise one experiment: one row per variant, ours beside the thesis's numbers.

    Args:
        summaries: one row per run (columns experiment, variant, seed, status, env, arch,
            pretrain, control, mean_score, propensity, success, ...); None or empty is allowed.
        experiment: the experiment to summarise.
        variants: row order; None takes the experiment's variants in sorted order.
        expected: runs expected per variant (an int for all, or per variant); None counts the
            variant's stored runs, done or failed.
        specs: variant -> {arch, pretrain, control, env}, used to find the thesis's row when
            the summaries hold no run of that variant (else the runs' own columns are used).
        n_boot, confidence, seed: the bootstrap interval of the average (fixed seed, so the
            table is reproducible).

    Returns:
        DataFrame with ``TABLE_COLUMNS``; NaN where a value is undefined (no done run, std of
        one run, no paper number).
    """
    runs = _experiment_runs(summaries, experiment)
    if variants is None:
        variants = sorted(runs["variant"].unique()) if len(runs) else []
    rows = []
    for variant in variants:
        vr = runs[runs["variant"] == variant] if len(runs) else runs
        done = vr[vr["status"] == "done"] if len(vr) else vr
        want = expected.get(variant) if isinstance(expected, Mapping) else expected
        want = int(vr["seed"].nunique()) if want is None and len(vr) else (want or 0)
        scores = done["mean_score"].to_numpy(dtype=float) if len(done) else np.array([])
        scores = scores[np.isfinite(scores)]
        ci = bootstrap_ci(scores, np.mean, n_boot=n_boot, confidence=confidence, seed=seed)
        paper = _paper_for(vr, (specs or {}).get(variant)) or {}
        rows.append(
            {
                "variant": variant,
                "runs": f"{len(done)}/{want}",
                "propensity %": percent(done["propensity"].to_numpy(bool)) if len(done) else math.nan,
                "success %": percent(done["success"].to_numpy(bool)) if len(done) else math.nan,
                "average": float(np.mean(scores)) if scores.size else math.nan,
                "std": float(np.std(scores, ddof=1)) if scores.size > 1 else math.nan,
                "IQM": float(iqm(scores)) if scores.size else math.nan,
                "CI low": ci.low,
                "CI high": ci.high,
                "paper propensity %": paper.get("propensity", math.nan),
                "paper success %": paper.get("success", math.nan),
                "paper average": paper.get("average", math.nan),
                "paper std": paper.get("std", math.nan),
            }
        )
    table = pd.DataFrame(rows, columns=TABLE_COLUMNS)
    numeric = [c for c in TABLE_COLUMNS if c not in ("variant", "runs")]
    table[numeric] = table[numeric].astype(float)
    return table


def compact_table(table: pd.DataFrame) -> pd.DataFrame:
    """The columns REPORT.md shows of an ``experiment_table``: the average with its interval in one
    cell, the thesis's average beside it, the paper's other columns and std / IQM left to the files.

    Columns: variant, [baseline, setting, value,] runs, propensity %, success %,
    average (95% CI), [thesis average].
    """
    keep = [c for c in ("variant", "baseline", "setting", "value", "runs", "propensity %", "success %") if c in table]
    out = table[keep].copy()
    out["average (95% CI)"] = [
        "-" if math.isnan(avg) else f"{avg:.1f} ({low:.1f}-{high:.1f})"
        for avg, low, high in zip(table["average"], table["CI low"], table["CI high"], strict=True)]
    if "paper average" in table:
        out["thesis average"] = table["paper average"]
    return out


SEED_COLUMNS = ("variant", "seed", "status", "mean_score", "max_score", "propensity", "success",
                "first_above_low", "first_above_high", "pretrain_xi", "pretrain_succeeded", "pretrain_attempt", "pretrain_attempts",
                "wall_s", "reused", "reason")
"""Per-run columns of ``seeds_table`` (those the summaries hold)."""


def seeds_table(summaries: pd.DataFrame, experiment: str) -> pd.DataFrame:
    """One row per stored run of ``experiment``: the per-seed values behind its table."""
    runs = _experiment_runs(summaries, experiment)
    return runs[[c for c in SEED_COLUMNS if c in runs]].reset_index(drop=True)


def _experiment_runs(summaries: pd.DataFrame | None, experiment: str) -> pd.DataFrame:
    if summaries is None or len(summaries) == 0 or "experiment" not in summaries:
        return pd.DataFrame(columns=["experiment", "variant", "seed", "status", "mean_score"])
    runs = summaries[summaries["experiment"] == experiment]
    return runs.sort_values(["variant", "seed"], kind="stable")


def _paper_for(variant_runs: pd.DataFrame, spec: Mapping[str, str] | None) -> dict | None:
    if spec is None and len(variant_runs) and all(k in variant_runs for k in _SPEC_KEYS):
        spec = variant_runs.iloc[0][list(_SPEC_KEYS)].to_dict()
    if spec is None:
        return None
    return paper_row(*(str(spec[k]) for k in _SPEC_KEYS))


def format_cell(value, column: str = "") -> str:
    """Render one cell: the column's display format for numbers, '-' for NaN/None."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return _FORMATS.get(column, "{:.1f}").format(float(value))
    return str(value)


def _cells(df: pd.DataFrame) -> list[list[str]]:
    return [
        [format_cell(v, c) for c, v in zip(df.columns, row, strict=True)]
        for row in df.itertuples(index=False)
    ]


def _is_numeric(df: pd.DataFrame, column: str) -> bool:
    return column == "runs" or pd.api.types.is_numeric_dtype(df[column])


def to_markdown(df: pd.DataFrame) -> str:
    """A GitHub-flavoured Markdown table (numbers right-aligned), ending in a newline."""

    def line(cells):
        return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"

    rule = ["---:" if _is_numeric(df, c) else "---" for c in df.columns]
    lines = [line(df.columns), "|" + "|".join(rule) + "|"]
    lines += [line(cells) for cells in _cells(df)]
    return "\n".join(lines) + "\n"


_LATEX_ESCAPES = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
}


def _latex_escape(text: str) -> str:
    return "".join(_LATEX_ESCAPES.get(ch, ch) for ch in str(text))


def to_latex(df: pd.DataFrame, caption: str | None = None, label: str | None = None) -> str:
    """A booktabs ``tabular`` (inside a ``table`` float when a caption is given)."""
    spec = "".join("r" if _is_numeric(df, c) else "l" for c in df.columns)
    body = [
        f"\\begin{{tabular}}{{{spec}}}",
        "\\toprule",
        " & ".join(_latex_escape(c) for c in df.columns) + " \\\\",
        "\\midrule",
        *(" & ".join(_latex_escape(c) for c in cells) + " \\\\" for cells in _cells(df)),
        "\\bottomrule",
        "\\end{tabular}",
    ]
    if caption is None:
        return "\n".join(body) + "\n"
    head = ["\\begin{table}[ht]", "\\centering", f"\\caption{{{_latex_escape(caption)}}}"]
    if label:
        head.append(f"\\label{{{label}}}")
    return "\n".join(head + body + ["\\end{table}"]) + "\n"


def write_table(
    df: pd.DataFrame, out_dir: str | Path, name: str, *, caption: str | None = None
) -> dict[str, Path]:
    """Write ``name.md``, ``name.csv`` and ``name.tex`` under ``out_dir`` (created if needed).

    Returns:
        {"md": path, "csv": path, "tex": path}.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {ext: out / f"{name}.{ext}" for ext in ("md", "csv", "tex")}
    paths["md"].write_text(to_markdown(df), encoding="utf-8")
    df.to_csv(paths["csv"], index=False, float_format="%.6g", lineterminator="\n")
    paths["tex"].write_text(to_latex(df, caption=caption, label=f"tab:{name}"), encoding="utf-8")
    for path in paths.values():
        wrote(path)
    return paths


PRETRAIN_CRITERIA = ("xi", "decay", "variance", "reach")
"""The success test's criteria (ncactl/pretrain_success.py); summary flags ``pretrain_<name>_ok``."""


def pretrain_table(summaries: pd.DataFrame, experiment: str, variants: Sequence[str] | None = None) -> pd.DataFrame:
    """One row per pre-training method: runs, final task loss and xi (mean, std), success %.

    "pretrain success %": the share of runs whose pre-training passed the whole success test
    (docs/method.md section 3); "<criterion> ok %": the share passing each criterion, where the
    summaries hold it; "attempts": mean attempts per run and "attempt failure %" the share of all
    attempts that failed, where the runs were success-gated (``pretrain_attempts``).
    """
    runs = summaries[(summaries["experiment"] == experiment) & (summaries["status"] == "done")]
    rows = []
    for variant in variants or sorted(runs["variant"].unique()):
        group = runs[runs["variant"] == variant]
        loss = pd.to_numeric(group.get("pretrain_loss", pd.Series(dtype=float)), errors="coerce")
        xi = pd.to_numeric(group.get("pretrain_xi", pd.Series(dtype=float)), errors="coerce")
        flags = group.get("pretrain_succeeded", pd.Series(dtype=bool)).astype(bool)
        row = {"variant": variant, "runs": len(group),
               "final loss": loss.mean() if len(loss) else np.nan,
               "final xi": xi.mean() if len(xi) else np.nan,
               "xi std": xi.std(ddof=1) if len(xi) > 1 else np.nan,
               "pretrain success %": 100.0 * flags.mean() if len(flags) else np.nan}
        for name in PRETRAIN_CRITERIA:
            if f"pretrain_{name}_ok" in runs:
                ok = group[f"pretrain_{name}_ok"].dropna().astype(bool)
                row[f"{name} ok %"] = 100.0 * ok.mean() if len(ok) else np.nan
        if "pretrain_attempts" in runs:
            tries = pd.to_numeric(group["pretrain_attempts"], errors="coerce").dropna()
            passed = group.loc[tries.index, "pretrain_succeeded"].astype(bool).sum()
            row["attempts"] = tries.mean() if len(tries) else np.nan
            row["attempt failure %"] = 100.0 * (1 - passed / tries.sum()) if tries.sum() else np.nan
        rows.append(row)
    return pd.DataFrame(rows)
