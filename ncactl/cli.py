"""The ``ncactl`` command line: a thin Typer layer over plain functions (docs/design.md, CLI contract).

Exit status: 0 success; 2 a usage or spec error (one message, no traceback); 1 a job failed
(the others still ran and were stored; the summary lists the failures).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import os
import sys
import typing
import warnings
from collections.abc import Callable
from enum import StrEnum
from importlib import metadata
from pathlib import Path
from typing import Annotated

os.environ.setdefault("OMP_NUM_THREADS", "1")

import typer  # noqa: E402
import yaml  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn  # noqa: E402
from rich.table import Table  # noqa: E402

from ncactl.interrupts import EXIT_STATUS, Interrupted  # noqa: E402
from ncactl.options import CHECKPOINT_EVERY_S, Backend, Device, OptionsError, ProtocolOptions, Weights  # noqa: E402
from ncactl.specs import SpecError, load_experiments  # noqa: E402
from ncactl.store import (  # noqa: E402
    CODE_VERSION,
    FULL_SCALE,
    Store,
    StoreError,
    ensure_writable_file,
    ensure_writable_folder,
    git_commit,
    mirror_to_mlflow,
    scale_suffix,
)

HELP = {"help_option_names": ["-h", "--help"]}


def _no_type_on_flags() -> None:
    """Typer labels every on/off flag ``<bool>`` in help; a flag takes no value, so it shows none."""
    shown = typer.core.TyperOption.display_type_rich

    def display_type_rich(self: typer.core.TyperOption, ctx: typer.Context) -> str | None:
        return None if self.is_bool_flag and self.metavar is None else shown(self, ctx)

    typer.core.TyperOption.display_type_rich = display_type_rich


_no_type_on_flags()
app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, context_settings=HELP,
                  rich_markup_mode="markdown",
                  help="Train neural cellular automata as robot controllers and reproduce the thesis "
                       "'Critically Pre-Trained NCA as Robot Controllers'. Specs live in experiments.yaml; "
                       "results in results/ (Parquet is the source of truth, MLflow a mirror).")
criticality_app = typer.Typer(no_args_is_help=True, context_settings=HELP, rich_markup_mode="markdown", help="Criticality tools: the Ising validation (Figs. 1-2) and the input reach of a trained NCA.")
app.add_typer(criticality_app, name="criticality")
console = Console(stderr=True)



class EvalWeights(StrEnum):
    final = "final"
    best = "best"
    both = "both"


ExperimentsOpt = Annotated[Path, typer.Option("--experiments", help="experiment spec file")]
ResultsOpt = Annotated[Path, typer.Option("--results", help="results directory (the store)")]
ScaleOpt = Annotated[str, typer.Option("--scale", help="named scale from experiments.yaml: smoke | full | long | full-lattices4")]
SeedsOpt = Annotated[int | None, typer.Option("--seeds", min=1, help="run seeds 0..N-1 (default: the spec's)")]
SeedOpt = Annotated[int | None, typer.Option("--seed", min=0, help="run this one seed")]
WorkersOpt = Annotated[int, typer.Option("--workers", min=1, help="parallel jobs (one torch thread each)")]
BackendOpt = Annotated[Backend, typer.Option("--backend", help="where jobs run: a local process pool or Ray")]
RayOpt = Annotated[str | None, typer.Option("--ray-address", help="join this Ray cluster (default: local)")]
ForceOpt = Annotated[bool, typer.Option("--force", help="rerun jobs that are already done")]
QuietOpt = Annotated[bool, typer.Option("--quiet", help="no progress display")]
DryRunOpt = Annotated[bool, typer.Option("--dry-run", help="list what each job would do (run, reuse, done) and its estimated cost from stored runs of the same kind; run nothing")]
MlflowOpt = Annotated[str | None, typer.Option("--mlflow-uri", help="MLflow tracking URI (default sqlite:///RESULTS/mlflow.db)")]
VariantOpt = Annotated[list[str] | None, typer.Option("--variant", help="run only this variant (repeatable)")]
WeightsOpt = Annotated[Weights, typer.Option("--weights", help="final (end of training) or best (best validation point)")]
EvalSeedOpt = Annotated[int, typer.Option("--eval-seed", "--seed", min=0,
                                          help="evaluation seed: draws the episodes, never a run seed (--seed: an old name for it)")]
NoMirrorOpt = Annotated[bool, typer.Option("--no-mlflow", help="skip the MLflow mirror (catch up later with `ncactl sync`)")]
SkipFailedOpt = Annotated[bool, typer.Option("--skip-failed", help="count jobs stored as failed as done (default: retry them)")]
DeviceOpt = Annotated[Device, typer.Option("--device", help="where training runs: cpu, or cuda where a GPU is present (not part of a run's identity)")]
CheckpointOpt = Annotated[float, typer.Option("--checkpoint-every", min=0.0, metavar="SECONDS",
                                              help="save a DDQN job's state this often: a killed job's rerun resumes there "
                                                   "with the same result; 0 saves none (an existing one is still resumed)")]


def mirror(store: Store, uri: str | None, quiet: bool = False, only_scale: bool = False) -> int:
    """Bring the MLflow mirror level with a progress bar; print its warning, if any; return the
    number of runs written (every scale's runs, or with ``only_scale`` those of ``store.scale``)."""
    with Progress(TextColumn("MLflow mirror"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, disable=quiet or not console.is_terminal, transient=True) as bar:
        task = bar.add_task("mirror", total=None)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            written = mirror_to_mlflow(store, uri, progress=lambda done, total: bar.update(task, completed=done, total=total),
                                       only_scale=only_scale)
    for warning in caught:
        if "MLflow mirror" in str(warning.message):
            console.print(f"[yellow]warning:[/] {warning.message}", soft_wrap=True, highlight=False)
    return written


def version_text() -> str:
    """``ncactl <package version> (code version <CODE_VERSION>, commit <git commit>)``."""
    try:
        package = metadata.version("ncactl")
    except metadata.PackageNotFoundError:
        package = "unknown"
    return f"ncactl {package} (code version {CODE_VERSION}, commit {git_commit()[:12]})"


@app.callback(invoke_without_command=True)
def root(ctx: typer.Context,
         version: Annotated[bool, typer.Option("--version", is_eager=True, help="print the version and exit")] = False) -> None:
    """Train neural cellular automata as robot controllers and reproduce the thesis."""
    if version:
        print(version_text())
        raise typer.Exit()
    if ctx.invoked_subcommand is None:
        print(ctx.get_help())
        raise typer.Exit()


def experiment_names(path: Path = Path("experiments.yaml")) -> str:
    """The experiment names of ``path`` (else of the repository's experiments.yaml), for help texts;
    "" when neither can be read (help must never fail)."""
    for candidate in (path, Path(__file__).resolve().parents[1] / "experiments.yaml"):
        try:
            return ", ".join(yaml.safe_load(candidate.read_text())["experiments"])
        except (OSError, KeyError, TypeError, yaml.YAMLError):
            continue
    return ""


def fail(message: str, code: int = 2) -> None:
    console.print(f"[bold red]error:[/] {message}", soft_wrap=True, highlight=False)
    raise typer.Exit(code)


PROTOCOL_OPTIONS = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=kind)
                    for name, kind, default in (
                        ("seeds", SeedsOpt, None), ("seed", SeedOpt, None), ("scale", ScaleOpt, FULL_SCALE),
                        ("experiments", ExperimentsOpt, Path("experiments.yaml")), ("results", ResultsOpt, Path("results")),
                        ("workers", WorkersOpt, 1), ("backend", BackendOpt, Backend.local), ("ray_address", RayOpt, None),
                        ("force", ForceOpt, False), ("dry_run", DryRunOpt, False), ("quiet", QuietOpt, False),
                        ("mlflow_uri", MlflowOpt, None),
                        ("no_mlflow", NoMirrorOpt, False), ("variant", VariantOpt, None),
                        ("skip_failed", SkipFailedOpt, False), ("device", DeviceOpt, Device.cpu),
                        ("checkpoint_every", CheckpointOpt, CHECKPOINT_EVERY_S))]
"""The options every protocol command shares, in the order its help lists them."""


def protocol_command(*, without: tuple[str, ...] = ()) -> Callable:
    """Give a protocol command the shared options (:data:`PROTOCOL_OPTIONS`, less ``without``).

    The command declares its own arguments and ``experiments: Path, options: ProtocolOptions``;
    Typer sees its own arguments followed by the shared options, and the command receives the
    shared ones parsed into one :class:`~ncactl.options.ProtocolOptions`.
    """
    shared = [p for p in PROTOCOL_OPTIONS if p.name not in without]

    def decorate(command: Callable) -> Callable:
        hints = typing.get_type_hints(command, include_extras=True)
        own = [p.replace(annotation=hints[p.name]) for p in inspect.signature(command).parameters.values()
               if p.name not in ("experiments", "options")]

        @functools.wraps(command)
        def wrapper(**values) -> None:
            given = {p.name: values.pop(p.name) for p in shared}
            experiments, variant, no_mlflow = given.pop("experiments"), given.pop("variant", None), given.pop("no_mlflow")
            try:
                options = ProtocolOptions(**given, variants=tuple(variant) if variant else None, mirror=not no_mlflow)
            except OptionsError as error:
                fail(str(error))
            command(**values, experiments=experiments, options=options)

        wrapper.__signature__ = inspect.Signature([*own, *shared])
        wrapper.__annotations__ = {p.name: p.annotation for p in [*own, *shared]}
        return wrapper

    return decorate


class ProtocolDisplay:
    """The progress bars and lines of a protocol command; its methods are
    :func:`ncactl.protocol.run_protocol`'s callbacks. Nothing is shown with ``--quiet``; off a
    terminal (a log file, ``nohup``) the current job's progress is a plain line every tenth of a stage."""

    def __init__(self, options: ProtocolOptions):
        self.options = options
        self.bar: Progress | None = None
        self.counts = {"done": 0, "reused": 0, "failed": 0, "skipped": 0, "busy": 0}
        self.lines = (not options.quiet and not console.is_terminal and options.workers == 1
                      and options.backend == Backend.local)
        self.stage = (0, -1)  # (total, last tenth printed) of the current job's stage

    def start(self, jobs: list) -> None:
        self.total = len(jobs)
        self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                            console=console, disable=self.options.quiet or not console.is_terminal)
        self.bar.start()
        self.overall = self.bar.add_task(f"{self.total} jobs", total=self.total)
        self.current = self.bar.add_task("current job", total=1,
                                         visible=self.options.workers == 1 and self.options.backend == Backend.local)

    def outcome(self, outcome) -> None:
        self.counts[outcome.status] += 1
        label = ", ".join(f"{v} {k}" for k, v in self.counts.items() if v)
        self.bar.update(self.overall, advance=1, description=f"{self.total} jobs ({label})")
        if outcome.status == "failed":
            console.print(f"[red]failed[/] {outcome.job}: {outcome.reason}")
        elif not self.options.quiet and outcome.status == "done":
            console.print(f"[green]done[/] {outcome.job} in {outcome.wall_s:.1f} s")

    def progress(self, done: int, total: int) -> None:
        self.bar.update(self.current, completed=done, total=total)
        if self.lines:
            tenth = 10 * done // max(total, 1)
            if total != self.stage[0] or tenth > self.stage[1]:
                self.stage = (total, tenth)
                console.print(f"  current job: step {done} of {total} ({10 * tenth}%)", highlight=False)

    def stop(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None


def run_protocol(names: list[str], experiments: Path, options: ProtocolOptions, stage: str | None = None) -> None:
    """:func:`ncactl.protocol.run_protocol` with a progress display, the MLflow mirror after it and
    a summary; exit 2 when it cannot start, 1 when any job failed, 130 when a signal stopped it."""
    from ncactl import protocol  # torch, gymnasium: import ncactl.protocol 6.5 s, ncactl.cli 2.4 s (measured)

    if options.dry_run:
        show_plan(names, experiments, options, stage)
        return
    display = ProtocolDisplay(options)
    try:
        summary = protocol.run_protocol(experiments, names, options, stage, on_start=display.start,
                                        on_outcome=display.outcome, progress=display.progress)
    except (SpecError, StoreError, RuntimeError) as error:
        display.stop()
        fail(str(error))
    except Interrupted as stop:
        display.stop()
        console.print(f"interrupted: {stop.done} done, {stop.not_started} not started ({stop}: nothing "
                      f"is stored for the jobs in flight; the same command runs the {stop.not_started})",
                      soft_wrap=True, highlight=False)
        raise typer.Exit(EXIT_STATUS) from None
    display.stop()
    if options.mirror:
        mirror(Store(options.results, options.scale), options.mlflow_uri, options.quiet)
    console.print(f"{', '.join(names)}{scale_suffix(options.scale)}: "
                  f"{summary.count('done')} done, {summary.count('reused')} reused, {summary.count('skipped')} already done, "
                  f"{summary.count('busy')} held by another process, {summary.count('failed')} failed",
                  soft_wrap=True, highlight=False)
    for outcome in summary.failed:
        console.print(f"  [red]failed[/] {outcome.job}: {outcome.reason}")
    if summary.failed:
        raise typer.Exit(1)


def show_plan(names: list[str], experiments: Path, options: ProtocolOptions, stage: str | None) -> None:
    """``--dry-run``: one line per experiment and variant with its jobs' actions and estimated cost."""
    from ncactl.commands.plan import plan_lines

    try:
        lines = plan_lines(names, load_experiments(experiments), options, stage)
    except SpecError as error:
        fail(str(error))
    for line in lines:
        console.print(line, soft_wrap=True, highlight=False)


@app.command()
@protocol_command()
def pretrain(experiment: Annotated[str, typer.Argument(help=f"experiment name in experiments.yaml: {experiment_names() or 'e.g. pretraining'}")],
             experiments: Path, options: ProtocolOptions) -> None:
    """Pre-train every variant of EXPERIMENT (standard / implicit / explicit, docs/method.md section 3).

    Weights are cached by a content hash, so `ncactl train` reuses them. For a train experiment
    (e.g. lunarlander) only the cache is filled: its run folders are written by `ncactl train`.
    Examples: `ncactl pretrain pretraining --seeds 2 --scale smoke`,
    `ncactl pretrain lunarlander --variant es --seed 9`.
    """
    run_protocol([experiment], experiments, options, stage="pretrain")


@app.command()
@protocol_command()
def train(experiment: Annotated[str, typer.Argument(help=f"experiment name in experiments.yaml: {experiment_names() or 'e.g. table3'}")],
          experiments: Path, options: ProtocolOptions) -> None:
    """Control-train every variant of EXPERIMENT (DDQN or ES), pre-training first when needed.

    Finished jobs are skipped (same run id); `--force` reruns them; jobs stored as failed run
    again unless `--skip-failed`. Ctrl-C (or SIGTERM) stops at once, stores nothing for the jobs in
    flight and exits 130; the same command then runs what is missing. A job whose training is
    already stored under another experiment (Table I "new" is Table III "standard") is reused:
    its run folder is copied, not trained again. Examples:
    `ncactl train table3 --seeds 10 --workers 2`, `ncactl train table5 --variant es --seed 0`.
    """
    run_protocol([experiment], experiments, options)


@app.command()
@protocol_command(without=("variant",))
def ablate(no_pre_process: Annotated[bool, typer.Option("--no-pre-process", help="the variant without the pre-process")] = False,
           no_post_process: Annotated[bool, typer.Option("--no-post-process", help="the variant without the post-process")] = False,
           *, experiments: Path, options: ProtocolOptions) -> None:
    """The Table II ablation. No switch: all four variants; `--no-post-process`: that variant only.

    `--no-pre-process --no-post-process` is the old architecture. Example:
    `ncactl ablate --no-post-process --seeds 10`, `ncactl ablate --no-pre-process --seed 3`.
    """
    variant = {(False, False): None, (True, False): "new-no-pre-process",
               (False, True): "new-no-post-process", (True, True): "old"}[(no_pre_process, no_post_process)]
    run_protocol(["table2"], experiments, dataclasses.replace(options, variants=(variant,) if variant else None))


@app.command()
def evaluate(run: Annotated[str, typer.Argument(help="a run folder, or a run id found in the store")],
             episodes: Annotated[int, typer.Option("--episodes", min=1, help="episodes")] = 10,
             max_steps: Annotated[int, typer.Option("--max-steps", min=1, help="episode cap")] = 2000,
             condition: Annotated[str, typer.Option("--condition", help="clean | noisy-update | damage | delete-input:I (input cell I)")] = "clean",
             weights: Annotated[EvalWeights, typer.Option("--weights", help="final (end of training), best (best validation point) or both")] = EvalWeights.both,
             gif: Annotated[Path | None, typer.Option("--gif", help="write an animation of one episode here (the best weights when both)")] = None,
             eval_seed: EvalSeedOpt = 0,
             results: ResultsOpt = Path("results")) -> None:
    """Evaluate a trained controller under a robustness condition; store and print the scores.

    By default both the final weights and the best ones (best validation point) are evaluated:
    a DDQN run's final weights can be far worse than its best. The episodes are added to the run
    folder's robustness.parquet, keyed by weights, condition, eval seed, episodes, max steps and
    code version: earlier rows are never replaced, and an evaluation already stored is shown, not
    run again. An episode's score depends on its seed alone. Examples:
    `ncactl evaluate results/runs/experiment=table3/variant=implicit/seed=3`,
    `ncactl evaluate RUN --weights best --condition damage --episodes 20 --gif run.gif`.
    """
    from ncactl.commands.evaluation import evaluate_run

    chosen = ["final", "best"] if weights == EvalWeights.both else [weights.value]
    if gif is not None:
        try:
            ensure_writable_file(gif)  # before any episode runs, for either weights
        except StoreError as error:
            fail(str(error))
    out = Table(title=f"{run}: {condition}, eval seed {eval_seed}")
    for which in chosen:
        try:
            table, added = evaluate_run(run, Store(results), episodes=episodes, max_steps=max_steps, condition=condition,
                                        weights=which, gif=gif if which == chosen[-1] else None, seed=eval_seed)
        except (StoreError, ValueError, SpecError) as error:
            fail(str(error))
        if not added:
            console.print(f"{which} weights: already stored (same condition, seed, episodes, max steps and code "
                          f"version): showing the stored episodes", highlight=False)
        if not out.columns:
            for column in ["weights", *table.columns]:
                out.add_column(str(column))
        for row in table.itertuples(index=False):
            out.add_row(which, *(f"{v:.1f}" if isinstance(v, float) else str(v) for v in row))
    Console().print(out)


@app.command()
def report(out: Annotated[Path | None, typer.Option("--out", help="report folder (default: RESULTS/report at scale full, RESULTS/scales/SCALE/report at any other)")] = None,
           scale: Annotated[str | None, typer.Option("--scale", help="the scale to report, whose seeds count as expected (default: full, or the one scale that has runs)")] = None,
           experiments: ExperimentsOpt = Path("experiments.yaml"), results: ResultsOpt = Path("results"),
           allow_empty: Annotated[bool, typer.Option("--allow-empty", help="render a report with no runs instead of exiting 2")] = False,
           readme: Annotated[Path | None, typer.Option("--readme", help="also copy the claims table (scale full only) into this Markdown file, between its <!-- claims:begin --> and <!-- claims:end --> lines (make report: README.md)")] = None,
           no_mlflow: Annotated[bool, typer.Option("--no-mlflow", "--no-sync-mlflow", help="skip the MLflow mirror (catch up later with `ncactl sync`; --no-sync-mlflow: an old name for it)")] = False,
           mlflow_uri: MlflowOpt = None) -> None:
    """Render Tables I-V, the LunarLander table, every figure and REPORT.md from the Parquet store.

    Without --scale: scale full, or the only scale that has runs; when several others have runs,
    or none has, it exits 2 and names the scales that have runs. Examples: `ncactl report`,
    `ncactl report --results results-smoke --scale smoke --no-mlflow`, `ncactl report --readme README.md`.
    """
    from ncactl.commands.report import build_report, copy_claims, pick_scale, readme_target

    try:
        specs = load_experiments(experiments)
        if scale is not None and scale not in specs.scale_names:
            raise SpecError(f"unknown scale {scale!r}; known: {', '.join(specs.scale_names)}")
        if not results.is_dir():
            raise StoreError(f"no results directory {results}")
        if out is None:  # the report goes into the results directory: it must be writable
            ensure_writable_folder(results, f"results directory {results} is not writable")
        chosen = pick_scale(results, scale, allow_empty=allow_empty)
        if scale is None and chosen != FULL_SCALE:
            console.print(f"no runs at scale {FULL_SCALE}: reporting scale {chosen}", highlight=False)
        if readme is not None:
            if chosen != FULL_SCALE:
                raise StoreError(f"--readme takes the claims table of scale {FULL_SCALE} (the protocol's), not {chosen}")
            readme_target(readme)
        store = Store(results, chosen)
        out = out or store.report_folder()
        ensure_writable_folder(out, f"report folder {out} is not writable")
        path, problems = build_report(store, specs, out, chosen)
        if readme is not None:
            copy_claims(path.parent, readme)
    except (SpecError, StoreError) as error:
        fail(str(error))
    for problem in problems:
        console.print(f"[yellow]skipped unreadable file:[/] {problem}")
    if not no_mlflow:
        mirror(Store(results), mlflow_uri)
    console.print(f"report written: {path}")


@app.command()
def sync(results: ResultsOpt = Path("results"), mlflow_uri: MlflowOpt = None,
         scale: Annotated[str | None, typer.Option("--scale", help="mirror only the runs of this scale (default: every scale)")] = None) -> None:
    """Bring the MLflow mirror level with the Parquet store (after MLflow was unavailable).

    Every scale's runs are mirrored (scale full into MLflow experiments `ncactl/<experiment>`,
    another scale into `ncactl/<experiment>@<scale>`) unless `--scale` names one. Runs missing from MLflow are added; a run that a stopped sync left partial (or that mirrors an
    earlier rerun of its job) is deleted and written again. Examples: `ncactl sync`,
    `ncactl sync --results results-smoke`, then `mlflow ui --backend-store-uri sqlite:///results/mlflow.db`.
    """

    if not results.is_dir():
        fail(f"no results directory {results}")
    if mlflow_uri is None:  # the default mirror lives in the results directory
        try:
            ensure_writable_folder(results, f"results directory {results} is not writable (the MLflow mirror lives there)")
        except StoreError as error:
            fail(str(error))
    if scale is not None:
        from ncactl.commands.report import scales_with_runs

        stored = scales_with_runs(results)
        if scale not in stored:
            fail(f"no runs at scale {scale} under {results}; scales with runs: {', '.join(stored) or 'none'}")
    added = mirror(Store(results, scale or FULL_SCALE), mlflow_uri, only_scale=scale is not None)
    console.print(f"{added} runs mirrored to MLflow (artifacts and MLflow's log beside its database; "
                  f"`mlflow ui --backend-store-uri {mlflow_uri or f'sqlite:///{results}/mlflow.db'}`)",
                  soft_wrap=True, highlight=False)


@app.command()
def prune(names: Annotated[list[str] | None, typer.Argument(metavar="[EXPERIMENT]...", help="experiments whose stale runs to remove (default: every experiment)")] = None,
          scale: ScaleOpt = FULL_SCALE, experiments: ExperimentsOpt = Path("experiments.yaml"),
          results: ResultsOpt = Path("results"),
          yes: Annotated[bool, typer.Option("--yes", help="remove them (default: list them, remove nothing)")] = False) -> None:
    """List, and with --yes remove, the stored runs that the report leaves out as stale.

    Stale: the run's experiment or variant is no longer in experiments.yaml, or its spec or code
    version is not the current one. Kept all the same: a folder whose manifest cannot be read, and
    one holding a training that a current job copies and no current run holds. Current runs,
    failed ones included, are never touched, nor the pre-training cache or the MLflow mirror.
    Committed runs stay readable in git history. Examples: `ncactl prune`, `ncactl prune sensitivity --yes`.
    """
    from ncactl.commands.prune import remove, stale_folders
    from ncactl.store import folder_parts

    try:
        specs = load_experiments(experiments)
        if not results.is_dir():
            raise StoreError(f"no results directory {results}")
        store = Store(results, scale)
        folders = store.run_folders()
        if scale not in specs.scale_names and not folders:
            raise SpecError(f"unknown scale {scale!r}; known: {', '.join(specs.scale_names)}")
        stored = {folder_parts(folder)[0] for folder in folders}
        unknown = [n for n in names or [] if n not in specs.names and n not in stored]
        if unknown:
            raise SpecError(f"unknown experiment {unknown[0]!r}: neither in {experiments} nor stored at scale {scale}")
        listing = stale_folders(store, specs, names or None)
        if yes and listing.remove:
            ensure_writable_folder(store.runs, f"results directory {results} is not writable")
    except (SpecError, StoreError) as error:
        fail(str(error))

    def say(folder: Path, what: str) -> None:
        console.print(f"{folder.relative_to(store.runs)}: {what}", highlight=False, soft_wrap=True)

    for run in listing.remove:
        say(run.folder, run.why)
    for run in listing.keep:
        say(run.folder, f"{run.why}; kept")
    for folder in listing.unreadable:
        say(folder, "manifest unreadable or incomplete; kept (look at it)")
    count = f"{len(listing.remove)} stale run folder{'' if len(listing.remove) == 1 else 's'} at scale {scale}"
    if not yes:
        console.print(f"{count}; nothing removed (--yes removes them)", highlight=False)
        return
    outcomes = remove(store, listing.remove)
    for folder in outcomes["busy"]:
        say(folder, "[yellow]left in place: a job is writing it now[/]")
    for folder in outcomes["changed"]:
        say(folder, "left in place: it holds another run now")
    console.print(f"{count}: {len(outcomes['removed'])} removed", highlight=False)


@criticality_app.command("reach")
def reach(run: Annotated[str, typer.Argument(help="a run folder (a pre-training or a control run), or a run id")],
          samples: Annotated[int, typer.Option("--samples", min=16, help="random observations (fresh lattices)")] = 512,
          weights: WeightsOpt = Weights.final,
          eval_seed: Annotated[int, typer.Option("--eval-seed", "--seed", min=0, help="seed of observations, lattices and fire masks (--seed: an old name for it)")] = 0,
          results: ResultsOpt = Path("results")) -> None:
    """How much of the observation the output cells carry: R^2 of a linear fit, stored in reach.parquet.

    Drives fresh lattices with random observations for two environment steps and regresses the
    output cells' information channels on them. Near 1: a readout can act on the input; near 0
    (chance is about n_obs / samples): the output cells are blind to it. Example:
    `ncactl criticality reach results/runs/experiment=pretraining/variant=explicit/seed=0`.
    Rows are added beside the stored ones (keyed by weights, samples, seed, code version), never
    replaced; a setting already stored is shown, not computed again.
    """
    from ncactl.commands.evaluation import REACH_KEYS, reach_of_run

    try:
        row, added = reach_of_run(run, Store(results), samples=samples, weights=weights.value, seed=eval_seed)
    except (StoreError, ValueError, SpecError) as error:
        fail(str(error))
    if not added:
        console.print("already stored (same weights, samples, seed and code version): showing the stored row",
                      highlight=False)
    out = Table(title=f"{run}: input reach ({weights.value} weights, {samples} samples)")
    out.add_column("measure")
    out.add_column("value", justify="right")
    for column in (c for c in row.columns if c not in REACH_KEYS):
        out.add_row(column, f"{float(row[column].iloc[0]):.3f}")
    Console().print(out)


@criticality_app.command("ising")
def ising(size: Annotated[list[int], typer.Option("--size", help="lattice size L (repeatable)")] = [16, 32],  # noqa: B006
          temperatures: Annotated[str, typer.Option("--temperatures", help="comma-separated temperatures")] =
          "1.8,1.9,2.0,2.1,2.15,2.2,2.25,2.3,2.35,2.4,2.5,2.6,2.8,3.0",
          equilibration: Annotated[int, typer.Option("--equilibration", min=0, help="sweeps before recording")] = 1000,
          record: Annotated[int, typer.Option("--record", min=10, help="recorded sweeps (L = 32 needs ~3000: its autocorrelation time is ~34 sweeps)")] = 3000,
          replicas: Annotated[int, typer.Option("--replicas", min=1, help="replicas per temperature")] = 8,
          seed: Annotated[int, typer.Option("--seed", min=0, help="the scan's seed: draws every replica's spins and Metropolis chain (the scan is stored like a run)")] = 0,
          results: ResultsOpt = Path("results")) -> None:
    """Figs. 1-2: correlation length against temperature and C(r) at three temperatures (2D Ising).

    The exact Tc = 2.269 is marked, beside the thesis's 2.18. Examples: `ncactl criticality ising`,
    `ncactl criticality ising --size 16 --temperatures 2.0,2.27,2.5 --record 500 --replicas 4`.
    """
    from ncactl.commands.ising import run_ising

    try:
        temps = [float(t) for t in temperatures.split(",") if t.strip()]
    except ValueError:
        fail(f"--temperatures must be comma-separated numbers, got {temperatures!r}")
    try:
        figures, peaks = run_ising(Store(results), sizes=size, temperatures=temps, equilibration=equilibration,
                                   record=record, replicas=replicas, seed=seed, console=console)
    except StoreError as error:
        fail(str(error))
    for L, peak in peaks.items():
        console.print(f"L = {L}: xi peaks at T = {peak:.3f} (exact Tc = 2.269)")
    for figure in figures:
        console.print(f"figure: {figure}")


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        console.print("interrupted; finished runs are stored, rerun to resume")
        sys.exit(130)


if __name__ == "__main__":
    main()
