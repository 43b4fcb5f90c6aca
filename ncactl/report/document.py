"""REPORT.md with every table and figure under a short factual caption (docs/method.md section 7).

Works on partial results: an experiment without runs gets a line saying so, missing and failed
runs are listed. Same inputs give byte-identical tables and REPORT.md (no timestamps, fixed
bootstrap seeds, sorted iteration).
"""

from __future__ import annotations

import math
import os
import re
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

import pandas as pd

from ncactl.env_facts import ENV_INFO, LUNARLANDER
from ncactl.report.claims import VERDICT_RULE, beside_first, claims_table
from ncactl.report.figures import lattice_channels, pretrain_curves, validation_curves, validation_points
from ncactl.report.holding import holding_lines
from ncactl.report.paper import paper_note
from ncactl.report.tables import (
    GLOSSARY,
    compact_table,
    experiment_table,
    pretrain_table,
    seeds_table,
    to_markdown,
    write_table,
)
from ncactl.report.written import tracking, wrote

__all__ = ["write_report"]

_XLABELS = {"ddqn": "optimisation step", "es": "generation"}
_SCORE_WORDS = {"steps": "steps balanced", "return": "episode return"}  # EnvInfo.score
_ROMAN = re.compile(r"[IVXLC]+")


def write_report(
    out_dir: str | Path,
    *,
    summaries: pd.DataFrame | None,
    evals: pd.DataFrame | None,
    metrics: pd.DataFrame | None,
    experiments: Mapping[str, Mapping],
    lattices: pd.DataFrame | None = None,
    extra_figures: Sequence[tuple[Path, str]] = (),
    missing: Sequence[str] = (),
    notes: str = "",
    findings: str = "",
    validation_stage: str | None = None,
    other_scales: Mapping[str, pd.DataFrame] | None = None,
    first_claims: pd.DataFrame | None = None,
    n_boot: int = 2000,
    seed: int = 0,
) -> Path:
    """Write tables/, figures/ and REPORT.md under ``out_dir``.

    Args:
        out_dir: the report folder (created if needed).
        summaries: one row per run (see ``tables.experiment_table``).
        evals: validation episodes (experiment, variant, seed, stage, step, episode, score, ...).
        metrics: long-format metrics (experiment, variant, seed, stage, step, key, value).
        experiments: name -> {"table": "I", "title": str, "variants": [names]}, optionally
            "seeds" (runs expected per variant) and "specs" (variant -> {arch, pretrain,
            control, env}); dict order is the report's order.
        lattices: final lattices for the channel figures, or None.
        extra_figures: (path, caption) of figures made elsewhere (e.g. the Ising figures);
            files outside ``out_dir`` are copied into figures/.
        missing: descriptions of runs the caller knows are missing, listed verbatim.
        notes: Markdown put under the title (e.g. scale, machine, code version).
        findings: a hand-written reading of the tables (Markdown), put after the claims and the glossary.
        validation_stage: the evals stage holding validation points (None: all rows).
        other_scales: scale -> summaries of the same experiments at another scale (e.g. long);
            the variants run there get a section with their rows beside this report's.
        first_claims: the first reproduction's claims (:mod:`ncactl.commands.first_reproduction`),
            shown beside the current verdicts; None: the claims table alone.
        n_boot, seed: bootstrap resamples and seed for tables and bands.

    Returns:
        The path of REPORT.md.
    """
    out = Path(out_dir)
    tables_dir, figures_dir = out / "tables", out / "figures"
    tables_dir.mkdir(parents=True, exist_ok=True)
    figures_dir.mkdir(parents=True, exist_ok=True)
    with tracking() as written:
        summaries = _frame(summaries)

        lines = ["# ncactl reproduction report", ""]
        if notes:
            lines += [notes.strip(), ""]
        lines += _claims_section(summaries, tables_dir, first_claims, n_boot=n_boot, seed=seed)
        lines += _glossary(n_boot=n_boot, seed=seed)
        if findings:
            lines += [findings.strip(), ""]
        lines += _overview(summaries, experiments, tables_dir)
        for name, info in experiments.items():
            lines += _experiment_section(
                name,
                info,
                summaries,
                evals,
                tables_dir,
                figures_dir,
                validation_stage=validation_stage,
                n_boot=n_boot,
                seed=seed,
            )
        lines += _scales_section(summaries, other_scales or {}, experiments, tables_dir, n_boot=n_boot, seed=seed)
        lines += _pretrain_section(metrics, summaries, figures_dir)
        lines += _lattice_section(lattices, experiments, figures_dir)
        lines += _extra_section(extra_figures, out, figures_dir)
        lines += _missing_section(summaries, experiments, missing)
        report = out / "REPORT.md"
        report.write_text("\n".join(lines).rstrip() + "\n", encoding="utf-8")
    for folder in (tables_dir, figures_dir):
        _clear_stale(folder, written)
    return report


RENDERED = re.compile(r"(table|seeds|scales|curves|lattice|pretrain|sensitivity)_.+\.(md|csv|tex|png)|(claims|runs)\.(md|csv|tex)")
"""The names of the files a report writes into its tables/ and figures/ folders."""


def _clear_stale(folder: Path, written: set[Path]) -> None:
    """After a render, remove the report-named files of ``folder`` it did not write, so a table or
    figure of an experiment that has no current runs any more does not outlive it. Files of other
    names (an Ising figure made by ``ncactl criticality ising``, a user's notes) are never touched."""
    for path in folder.iterdir():
        if path.is_file() and RENDERED.fullmatch(path.name) and path.resolve() not in written:
            path.unlink()


def _frame(df: pd.DataFrame | None) -> pd.DataFrame:
    cols = ["experiment", "variant", "seed", "status"]
    if df is None or len(df) == 0 or not all(c in df for c in cols):
        return pd.DataFrame(columns=cols)
    return df.sort_values(["experiment", "variant", "seed"], kind="stable").reset_index(drop=True)


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", str(name)).strip("-") or "experiment"


def _label(name: str, info: Mapping) -> str:
    table = str(info.get("table") or "").strip()
    if not table:
        return name
    return f"Table {table}" if _ROMAN.fullmatch(table) else table


def _claims_section(summaries: pd.DataFrame, tables_dir: Path, first: pd.DataFrame | None, *,
                    n_boot: int, seed: int) -> list[str]:
    table = claims_table(summaries, n_boot=n_boot, seed=seed)
    intro = ("One row per claim; ours from the current runs of the experiment named under source (the "
             "averages: each run's mean validation score over its training curve, averaged over runs).")
    if first is not None and len(first):
        table = beside_first(table, first)
        commit = str(first["commit"].iloc[0])[:7]
        intro += (f" Beside it, the first reproduction's verdict by the same rules (CODE_VERSION "
                  f"{first['code_version'].iloc[0]}, its {first['runs'].iloc[0]} runs as committed at {commit}), "
                  "and where both ran and the verdicts differ, what the runs behind the claim now do differently.")
    write_table(table, tables_dir, "claims", caption="The thesis's claims against the stored runs")
    return ["## The thesis's claims, checked", "", intro, "",
            to_markdown(table), VERDICT_RULE.format(n_boot=n_boot, seed=seed), ""]


def _glossary(*, n_boot: int, seed: int) -> list[str]:
    """What every column of the tables below means, said once."""
    return ["## Glossary", "", *(f"- {entry.format(n_boot=n_boot, seed=seed)}" for entry in GLOSSARY),
            "- **pre-training tables**: final loss (mean of the last 50 steps), final xi (the correlation length "
            "by the fixed measurement protocol; 0: no correlation above the fit's floor, 1000: the fit's cap, a "
            "flat C(r)), pretrain success % (the success test: xi inside the lattice, C(r) not flat, the lattice "
            "alive, the output cells seeing the observation), each criterion's ok %, and where gated the mean "
            "attempts per run and the share of attempts that failed (docs/method.md section 3).",
            "- **reach**: R^2 of a linear fit of the output cells' information channels on the observation "
            "(`ncactl criticality reach`); near 0 the outputs are blind to the input.",
            "- **files**: `tables/table_<experiment>.csv` holds every column (std, IQM, the thesis's propensity "
            "and success), `tables/seeds_<experiment>.csv` one row per run.", ""]


def _overview(summaries: pd.DataFrame, experiments: Mapping[str, Mapping], tables_dir: Path) -> list[str]:
    summaries = summaries.assign(counted=_counted(summaries))
    rows = []
    for name, info in experiments.items():
        seeds = info.get("seeds")
        expected = int(seeds) * len(info.get("variants", [])) if seeds else None
        rows.append({"experiment": name, "table": _label(name, info), "variants": len(info.get("variants", [])),
                     "expected": "-" if expected is None else str(expected),
                     **_run_counts(summaries[summaries["experiment"] == name])})
    rows.append({"experiment": "all", "table": "", "variants": sum(r["variants"] for r in rows), "expected": "",
                 **_run_counts(summaries[summaries["experiment"].isin(list(experiments))])})
    df = pd.DataFrame(rows, columns=["experiment", "table", "variants", "done", "failed", "expected", "job hours"])
    write_table(df, tables_dir, "runs", caption="Stored runs per experiment")
    return [
        "## Runs",
        "",
        "Stored runs per experiment (done: finished; failed: ended with an error or a "
        "diverged model; expected: seeds x variants where the experiment states its seeds).",
        "",
        "job hours: the summed wall time of the jobs that ran under the experiment, pre-training "
        "included. A run copied from an identical training of another experiment counts as a run "
        "of both, but its hours count only where it ran (or, where no current run trained it, in "
        "its first copy). Jobs shared the machine's cores, so this "
        "is wall time, not core time.",
        "",
        to_markdown(df),
        *_machine_hours(float(df["job hours"].iloc[-1])),
    ]


def _machine_hours(job_hours: float) -> list[str]:
    """The current runs' cost in machine hours, as ``make reproduce`` runs it (two jobs on two cores)."""
    if not math.isfinite(job_hours):
        return []
    return ["", f"All current runs: {job_hours:.1f} job hours, about {job_hours / 2:.1f} machine hours on a 2-core "
                "machine running two jobs at a time (`make reproduce`'s WORKERS=2).", ""]


def _run_counts(runs: pd.DataFrame) -> dict:
    """The runs table's done / failed / job hours cells for one experiment's runs (or all)."""
    return {"done": int((runs["status"] == "done").sum()), "failed": int((runs["status"] == "failed").sum()),
            "job hours": _job_hours(runs)}


def _counted(runs: pd.DataFrame) -> pd.Series:
    """Whose wall time the job hours count: every run that trained, and of the copies of a training
    no run of ``runs`` trained (its source rerun under another spec, stale, or removed), the first."""
    if "reused" not in runs:
        return pd.Series(True, index=runs.index)
    copied = runs["reused"].fillna(False).astype(bool)
    if "training_key" not in runs:
        return ~copied
    keys = runs["training_key"]
    orphans = copied & ~keys.isin(set(keys[~copied].dropna())) & keys.notna()
    first = runs[orphans].sort_values(["experiment", "variant", "seed"]).drop_duplicates("training_key").index
    return ~copied | runs.index.isin(first)


def _job_hours(runs: pd.DataFrame) -> float:
    """Summed wall time in hours of the counted runs (:func:`_counted`); NaN when none or any is unknown."""
    if len(runs) == 0 or "wall_s" not in runs:
        return math.nan
    ran = runs[runs["counted"] if "counted" in runs else _counted(runs)]
    wall = pd.to_numeric(ran["wall_s"], errors="coerce")
    return math.nan if wall.isna().any() else float(wall.sum()) / 3600


def _experiment_section(
    name: str,
    info: Mapping,
    summaries: pd.DataFrame,
    evals: pd.DataFrame | None,
    tables_dir: Path,
    figures_dir: Path,
    *,
    validation_stage: str | None,
    n_boot: int,
    seed: int,
) -> list[str]:
    label = _label(name, info)
    title = str(info.get("title") or name)
    lines = [f"## {label}: {title}", "", f"Experiment `{name}`.", ""]
    runs = summaries[summaries["experiment"] == name]
    if len(runs) == 0:
        return lines + [f"No runs stored for experiment `{name}` yet.", ""]
    variants = list(info.get("variants") or sorted(runs["variant"].unique()))
    if "control" in runs and (runs["control"] == "none").all():
        table = pretrain_table(summaries, name, variants)
        slug = _slug(name)
        caption = f"{title} (columns: see the glossary)."
        write_table(table, tables_dir, f"table_{slug}", caption=caption)
        write_table(seeds_table(summaries, name), tables_dir, f"seeds_{slug}", caption=f"{title}: every run")
        return lines + [f"**{label}.** {caption}", "", to_markdown(table), _files(slug), ""]
    table = experiment_table(
        summaries,
        name,
        variants,
        expected=info.get("seeds"),
        specs=info.get("specs"),
        n_boot=n_boot,
        seed=seed,
    )
    settings = info.get("settings")
    if settings:  # a sensitivity experiment: each row says what it changes; the thesis has no such rows
        table = table[[c for c in table.columns if not c.startswith("paper ")]]
        for position, column in enumerate(("baseline", "setting", "value"), start=1):
            table.insert(position, column, [settings.get(v, {}).get(column, "-") for v in table["variant"]])
    slug = _slug(name)
    n_done = int((runs["status"] == "done").sum())
    n_failed = int((runs["status"] == "failed").sum())
    caption = f"{title}. {n_done} runs done, {n_failed} failed (columns: see the glossary)."
    write_table(table, tables_dir, f"table_{slug}", caption=caption)
    write_table(seeds_table(summaries, name), tables_dir, f"seeds_{slug}", caption=f"{title}: every run")
    lines += [f"**{label}.** {caption}", "", to_markdown(compact_table(table)), _files(slug), ""]
    lines += _paper_notes(runs, variants)

    env = _single(runs, "env")
    facts = ENV_INFO.get(env)
    thresholds = (facts.success_low, facts.success_high) if facts else None
    done_evals = _done_only(evals, runs)
    if env == LUNARLANDER and facts:  # success % counts one point above 200; these lines count landing policies
        mlp = sorted(runs.loc[runs["arch"] == "mlp", "variant"].unique()) if "arch" in runs else []
        points = validation_points(done_evals, name, stage=validation_stage)
        lines += holding_lines(points, variants, facts.success_high, mlp)
    controls = sorted(runs["control"].dropna().unique()) if "control" in runs else []
    xlabel = (
        " / ".join(f"{_XLABELS.get(c, 'step')} ({c.upper()})" for c in controls)
        if len(controls) > 1
        else _XLABELS.get(controls[0] if controls else "", "training step")
    )
    figure = validation_curves(
        done_evals,
        name,
        variants,
        figures_dir / f"curves_{slug}.png",
        title=f"{label}: {title}",
        stage=validation_stage,
        xlabel=xlabel,
        ylabel=f"validation score ({_SCORE_WORDS[facts.score]})" if facts else "validation score",
        thresholds=thresholds,
        n_boot=n_boot,
        seed=seed,
    )
    if figure is None:
        return lines + [f"No validation points stored for experiment `{name}`.", ""]
    lines += [
        f"![{label} validation curves](figures/{figure.name})",
        "",
        f"*Figure: {label}, validation score during training. Top: every run, one panel "
        "per variant (done runs only); a point is the mean score over that validation's "
        "episodes. Bottom: "
        "mean over runs with a pointwise 95% percentile bootstrap band (runs resampled, "
        f"{n_boot} resamples, seed {seed})."
        + (
            f" Dotted / dashed: the propensity ({thresholds[0]:g}) and success "
            f"({thresholds[1]:g}) thresholds."
            if thresholds
            else ""
        )
        + "*",
        "",
    ]
    return lines


def _files(slug: str) -> str:
    return (f"Files: [md](tables/table_{slug}.md), [csv](tables/table_{slug}.csv), [tex](tables/table_{slug}.tex); "
            f"every run: [csv](tables/seeds_{slug}.csv).")


def _done_only(evals: pd.DataFrame | None, runs: pd.DataFrame) -> pd.DataFrame | None:
    """Validation rows of the experiment's done runs (failed runs are left out, as in the table)."""
    if evals is None or len(evals) == 0 or "experiment" not in evals:
        return None
    keys = ["experiment", "variant", "seed"]
    done = runs.loc[runs["status"] == "done", keys].drop_duplicates()
    return evals.merge(done, on=keys, how="inner")


def _single(runs: pd.DataFrame, column: str) -> str:
    if column not in runs:
        return ""
    values = sorted(str(v) for v in runs[column].dropna().unique())
    return values[0] if len(values) == 1 else ""


def _paper_notes(runs: pd.DataFrame, variants: Sequence[str]) -> list[str]:
    if "env" not in runs or "control" not in runs:
        return []
    by_note: dict[str, list[str]] = {}  # one line per note, naming every variant it applies to
    for variant in variants:
        vr = runs[runs["variant"] == variant]
        if len(vr):
            arch = str(vr.iloc[0]["arch"]) if "arch" in vr else ""
            note = paper_note(str(vr.iloc[0]["env"]), str(vr.iloc[0]["control"]), arch)
            if note:
                by_note.setdefault(note, []).append(f"`{variant}`")
    notes = [f"- {', '.join(names)}: {note}." for note, names in by_note.items()]
    return notes + [""] if notes else []


def _scales_section(summaries: pd.DataFrame, other_scales: Mapping[str, pd.DataFrame],
                    experiments: Mapping[str, Mapping], tables_dir: Path, *, n_boot: int, seed: int) -> list[str]:
    """Every variant run at another scale: its row there beside its row here (this report's scale)."""
    parts = []
    for name, info in experiments.items():
        ran = [v for v in info.get("variants") or []
               if any(len(f) and ((f["experiment"] == name) & (f["variant"] == v)).any() for f in other_scales.values())]
        if not ran:
            continue
        by_scale = {scale: compact_table(experiment_table(frame, name, ran, n_boot=n_boot, seed=seed))
                    for scale, frame in {"(this report)": summaries, **other_scales}.items()}
        rows = [table.iloc[[i]].assign(scale=scale) for i in range(len(ran)) for scale, table in by_scale.items()
                if table["runs"].iloc[i] != "0/0"]  # variant by variant, this scale first
        table = pd.concat(rows, ignore_index=True).drop(columns=["thesis average"], errors="ignore")
        table = table[["variant", "scale", *[c for c in table.columns if c not in ("variant", "scale")]]]
        write_table(table, tables_dir, f"scales_{_slug(name)}", caption=f"{_label(name, info)} at every scale")
        parts += [f"**{_label(name, info)}** (`{name}`).", "", to_markdown(table).rstrip(), ""]
    if not parts:
        return []
    return ["## Other scales beside this one", "",
            "Variants also run at another scale of experiments.yaml (for example `long`: 3x the paper's DDQN "
            "steps and ES generations, not the thesis's budget), each beside its row in this report. Each "
            "scale has its own report with every table and figure.", ""] + parts


def _pretrain_section(metrics: pd.DataFrame | None, summaries: pd.DataFrame, figures_dir: Path) -> list[str]:
    lines = ["## Pre-training", ""]
    loss = pretrain_curves(
        metrics,
        summaries,
        "pretrain/loss",
        figures_dir / "pretrain_loss.png",
        title="Pre-training loss (cf. thesis Fig. 13)",
        ylabel="loss",
    )
    xi = pretrain_curves(
        metrics,
        summaries,
        "pretrain/xi",
        figures_dir / "pretrain_xi.png",
        title="Correlation length during pre-training (cf. thesis Figs. 14, 16)",
        ylabel="correlation length xi (cells)",
    )
    grouping = (
        "Thin lines: single pre-training runs; thick: their mean per architecture and "
        "pre-training method. A pre-training shared by several experiments is drawn once."
    )
    if loss is None and xi is None:
        return lines + ["No pre-training metrics stored.", ""]
    if loss is not None:
        lines += [
            f"![pre-training loss](figures/{loss.name})",
            "",
            f"*Figure: pre-training loss (`pretrain/loss`) over pre-training steps. {grouping}*",
            "",
        ]
    if xi is not None:
        lines += [
            f"![pre-training xi](figures/{xi.name})",
            "",
            "*Figure: correlation length xi (`pretrain/xi`) of the NCA over pre-training "
            f"steps, standard vs implicit vs explicit. {grouping}*",
            "",
        ]
    return lines


def _lattice_section(
    lattices: pd.DataFrame | None, experiments: Mapping[str, Mapping], figures_dir: Path
) -> list[str]:
    if lattices is None or len(lattices) == 0 or "experiment" not in lattices:
        return []
    lines = ["## Lattices", ""]
    stored = set(lattices["experiment"].unique())
    order = [n for n in experiments if n in stored] + sorted(stored - set(experiments))
    for name in order:
        label = _label(name, experiments.get(name, {}))
        path = lattice_channels(
            lattices,
            figures_dir / f"lattice_{_slug(name)}.png",
            experiment=name,
            title=f"{label}: final lattices",
        )
        if path is not None:
            lines += [
                f"![{label} lattices](figures/{path.name})",
                "",
                f"*Figure: {label} (cf. thesis Figs. 7, 15), the two highest-variance "
                "information channels of the final lattice of a badly- and a well-performing "
                "run (labels as stored). White: positive, black: negative, grey: zero.*",
                "",
            ]
    return lines


def _extra_section(extra: Sequence[tuple[Path, str]], out: Path, figures_dir: Path) -> list[str]:
    if not extra:
        return []
    lines = ["## Further figures", ""]
    for path, caption in extra:
        path = Path(path)
        if not path.is_file():
            lines += [f"Figure not found: `{path.name}` ({caption}).", ""]
            continue
        if not path.resolve().is_relative_to(out.resolve()):
            target = figures_dir / path.name
            if path.resolve() != target.resolve():
                shutil.copyfile(path, target)
            path = wrote(target)
        rel = Path(os.path.relpath(path.resolve(), out.resolve())).as_posix()
        lines += [f"![{caption}]({rel})", "", f"*Figure: {caption}*", ""]
    return lines


def _missing_section(
    summaries: pd.DataFrame, experiments: Mapping[str, Mapping], missing: Sequence[str]
) -> list[str]:
    lines = ["## Missing and failed runs", ""]
    absent = [n for n in experiments if not (summaries["experiment"] == n).any()]
    short = []
    for name, info in experiments.items():
        seeds = info.get("seeds")
        runs = summaries[summaries["experiment"] == name]
        for variant in info.get("variants", []) if seeds and len(runs) else []:
            have = int(runs.loc[runs["variant"] == variant, "seed"].nunique())
            if have < int(seeds):
                short.append(f"- `{name}` / `{variant}`: {have} of {int(seeds)} runs stored.")
    failed = summaries[summaries["status"] == "failed"]
    if absent:
        lines += ["Experiments with no stored run:", ""]
        lines += [f"- `{n}` ({_label(n, experiments[n])})" for n in absent] + [""]
    if short:
        lines += ["Variants with fewer runs than expected:", ""] + short + [""]
    if missing:
        lines += ["Missing runs reported by the store:", ""]
        lines += [f"- {m}" for m in missing] + [""]
    if len(failed):
        lines += ["Failed runs (excluded from every metric, counted in `runs`):", ""]
        for row in failed.itertuples(index=False):
            reason = getattr(row, "reason", None)
            tail = f": {reason}" if isinstance(reason, str) and reason else ""
            lines.append(f"- `{row.experiment}` / `{row.variant}` / seed {row.seed}{tail}")
        lines.append("")
    if not (absent or short or missing or len(failed)):
        lines += ["None.", ""]
    return lines
