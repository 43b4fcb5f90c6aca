"""``ncactl report``: read the Parquet store, hand the frames to the report package.

Reads only Parquet and manifests (never MLflow, never torch). Unreadable files are named and
skipped; missing runs, and stale ones (spec or code changed since they ran), are listed in REPORT.md.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from ncactl.report import write_report
from ncactl.report.splice import check, splice_file
from ncactl.specs import Experiments, SpecError, spec_differences
from ncactl.store import FULL_SCALE, Store, StoreError, collect, run_id, run_table, summaries


def _experiment_table(experiments: Experiments, scale: str) -> dict[str, dict]:
    table = {}
    for name in experiments.names:
        entry = experiments.entry(name)
        specs, seeds = {}, 0
        for variant in entry.variants:
            spec = experiments.resolve(name, variant, scale)
            seeds = max(seeds, spec.seeds)
            specs[variant] = {"arch": spec.arch, "pretrain": spec.pretrain.method,
                              "control": spec.control if spec.stage == "train" else "none", "env": spec.env.id}
        table[name] = {"table": entry.table, "title": entry.title, "variants": list(entry.variants),
                       "specs": specs, "seeds": seeds}
        if entry.baselines:
            table[name]["settings"] = _settings(experiments, name, scale)
    return table


def _settings(experiments: Experiments, name: str, scale: str) -> dict[str, dict[str, str]]:
    """Variant -> {baseline, setting, value} of a sensitivity experiment (its rows, described)."""
    entry = experiments.entry(name)
    bases = {spec.arch: spec for spec in (experiments.resolve(name, b, scale) for b in entry.baselines)}
    rows = {}
    for variant in entry.variants:
        spec = experiments.resolve(name, variant, scale)
        base = bases.get(spec.arch)
        if base is None:
            rows[variant] = {"baseline": "-", "setting": "-", "value": "-"}
            continue
        changed = spec_differences(base, spec)
        rows[variant] = {"baseline": base.variant,
                         "setting": ", ".join(changed) or "(baseline)",
                         "value": ", ".join(str(v) for v in changed.values()) or "-"}
    return rows


def _lattices(store: Store, frame: pd.DataFrame) -> pd.DataFrame | None:
    """Final lattices of the best and the worst run of every experiment (Figs. 7, 15)."""
    if frame.empty or "max_score" not in frame:
        return None
    rows = []
    done = frame[(frame["status"] == "done") & frame["max_score"].notna()]
    for experiment, group in done.groupby("experiment"):
        if len(group) < 2:
            continue
        for label, row in (("good", group.loc[group["max_score"].idxmax()]),
                           ("bad", group.loc[group["max_score"].idxmin()])):
            lattice = run_table(store.run_dir(experiment, row["variant"], int(row["seed"])), "lattice")
            if lattice is not None:
                lattice.insert(0, "label", label)
                lattice.insert(0, "seed", int(row["seed"]))
                lattice.insert(0, "variant", row["variant"])
                lattice.insert(0, "experiment", experiment)
                rows.append(lattice)
    return pd.concat(rows, ignore_index=True) if rows else None


def stale_runs(frame: pd.DataFrame, experiments: Experiments, scale: str) -> tuple[pd.Series, list[str]]:
    """Which stored runs no longer match experiments.yaml and the code version.

    A run is current when its manifest's run id equals the id its experiment, variant and seed
    resolve to now; anything else (a changed spec, a bumped CODE_VERSION, an experiment or
    variant no longer in the file) is stale and must not enter a table.

    Returns:
        (bool Series over ``frame``'s rows, True = current; one line per stale run).
    """
    current, lines = [], []
    for row in frame.itertuples(index=False):
        stale = staleness(row.experiment, row.variant, int(row.seed), row.run_id, experiments, scale)
        current.append(stale is None)
        if stale is not None:
            hint = f"; {stale.hint}" if stale.hint else ""
            lines.append(f"`{row.experiment}` / `{row.variant}` / seed {row.seed}: {stale.why} (left out{hint})")
    return pd.Series(current, index=frame.index, dtype=bool), lines


@dataclass(frozen=True)
class Staleness:
    """Why a stored run is stale, and the command that brings its job up to date ("" when none does)."""

    why: str
    hint: str = ""


def staleness(experiment: str, variant: str, seed: int, stored_id: str, experiments: Experiments,
              scale: str) -> Staleness | None:
    """Why a stored run is stale (None: it is current), as :func:`stale_runs` says it."""
    try:
        expected = run_id(experiments.resolve(experiment, variant, scale), seed)
    except SpecError:
        return Staleness("stale, no longer in experiments.yaml")
    if stored_id == expected:
        return None
    scale_option = "" if scale == FULL_SCALE else f" --scale {scale}"
    return Staleness("stale, its spec or code version differs from the current one",
                     f"rerun with `ncactl train {experiment} --variant {variant} --seed {seed}{scale_option}`, "
                     "which reruns it")


@contextmanager
def _readme_errors(readme: Path) -> Iterator[None]:
    """The README-block errors of :func:`readme_target` and :func:`copy_claims`, said as StoreError."""
    try:
        yield
    except FileNotFoundError as error:
        raise StoreError(f"no file {error.filename or readme} to copy the claims table from or into") from error
    except ValueError as error:
        raise StoreError(f"{readme}: {error} to copy the claims table into") from error


def readme_target(readme: Path) -> None:
    """Check, before a report is rendered, that ``readme`` has the claims block :func:`copy_claims` fills.

    Raises:
        StoreError: ``readme`` is missing or has no single ``<!-- claims:begin -->`` ... ``<!-- claims:end -->`` block.
    """
    with _readme_errors(readme):
        check(readme, "claims")


def copy_claims(report: Path, readme: Path) -> None:
    """Put the claims table of the report in folder ``report`` into ``readme``'s ``claims`` block
    (StoreError as :func:`readme_target` says; nothing is written then)."""
    with _readme_errors(readme):
        splice_file(readme, "claims", report / "tables" / "claims.md")


def scales_with_runs(root: Path) -> dict[str, int]:
    """Scale -> number of stored run folders, for every scale of ``root`` that holds runs."""
    counts = {scaled.scale: len(scaled.run_folders()) for scaled in Store(root).scales()}
    return {scale: count for scale, count in counts.items() if count}


def pick_scale(root: Path, scale: str | None, *, allow_empty: bool = False) -> str:
    """The scale to report: ``scale``, or (None) full when it has runs, else the one scale that has.

    Raises:
        StoreError: the results directory is missing; it holds no runs (at ``scale``) and
            ``allow_empty`` is off; or, without ``scale``, several other scales have runs.
    """
    if not Path(root).is_dir():
        raise StoreError(f"no results directory {root}")
    have = scales_with_runs(root)
    listed = ", ".join(f"{name} ({count} runs)" for name, count in have.items()) or "none"
    if scale is None:
        if FULL_SCALE in have or (not have and allow_empty):
            return FULL_SCALE
        if len(have) == 1:
            return next(iter(have))
        hint = "; ask for one with --scale <scale>" if have else "; train first, or pass --allow-empty"
        raise StoreError(f"no runs at scale {FULL_SCALE} under {root}; scales with runs: {listed}{hint}")
    if scale not in have and not allow_empty:
        raise StoreError(f"no runs at scale {scale} under {root}; scales with runs: {listed} "
                         f"(--allow-empty renders an empty report)")
    return scale


def build_report(store: Store, experiments: Experiments, out: Path | None = None,
                 scale: str = "full") -> tuple[Path, list[str]]:
    """Write the report; return (REPORT.md path, unreadable files skipped).

    ``scale`` says how many seeds every experiment expects (missing runs are listed).
    """
    out = out or store.report_folder()
    frame, problems = summaries(store)
    evals, bad_evals = collect(store, "evals")
    metrics, bad_metrics = collect(store, "metrics")
    problems += bad_evals + bad_metrics
    if not frame.empty:
        bad_runs = {p.split(":")[0].rsplit("/", 1)[0] for p in bad_evals + bad_metrics}
        keep = [str(store.run_dir(r.experiment, r.variant, r.seed)) not in bad_runs for r in frame.itertuples()]
        frame = frame[keep]
    stale: list[str] = []
    if not frame.empty:
        current, stale = stale_runs(frame, experiments, scale)
        frame = frame[current]
        if metrics is not None and len(metrics):
            keys = ["experiment", "variant", "seed"]
            metrics = metrics.merge(frame[keys].drop_duplicates(), on=keys, how="inner")
    extra = []
    for name, caption in (("ising_xi_vs_temperature.png",
                           "Fig. 1: correlation length of the 2D Ising model against temperature "
                           "(median over replicas, IQR band); exact Tc = 2.269 solid, the thesis's 2.18 dashed."),
                          ("ising_correlation_profiles.png",
                           "Fig. 2: dynamic correlation C(r) of the 2D Ising model below, at and above Tc.")):
        for path in (out / "figures" / name, store.ising_figures_folder() / name):
            if path.is_file():
                extra.append((path, caption))
                break
    notes = (f"Rendered by `ncactl report` from {len(frame)} stored runs under `{store.runs}`, "
             f"against the seeds of scale `{scale}`. "
             f"Our numbers beside the thesis's; thresholds and definitions as in docs/method.md section 7.")
    findings = store.findings() or ""  # hand-written reading of this scale's tables, committed
    first = store.first_reproduction_claims() if scale == FULL_SCALE else None
    path = write_report(out, summaries=frame, evals=evals, metrics=metrics,
                        experiments=_experiment_table(experiments, scale), lattices=_lattices(store, frame),
                        extra_figures=extra, missing=stale, notes=notes, findings=findings,
                        validation_stage="validation",
                        other_scales=other_scales(store, experiments) if scale == FULL_SCALE else None,
                        first_claims=first)
    return path, problems


def other_scales(store: Store, experiments: Experiments) -> dict[str, pd.DataFrame]:
    """Scale -> its current runs' summaries, for every scale but full that holds current runs
    (shown beside full in the full report; stale runs left out as in each scale's own report)."""
    frames = {}
    for scaled in store.scales():
        if scaled.scale == FULL_SCALE:
            continue
        frame, _ = summaries(scaled)
        if frame.empty:
            continue
        current, _ = stale_runs(frame, experiments, scaled.scale)
        if current.any():
            frames[scaled.scale] = frame[current]
    return frames
