"""The thesis's claims, one row each, checked against the stored runs (the report's first table).

Every claim compares two variants of one experiment by their runs' curve means (the "average" of
the tables), or counts runs against a threshold. The verdict follows a fixed rule, so the same
runs give the same verdict:

- ``greater`` (A beats B): the 95% percentile bootstrap interval of mean(A) - mean(B), runs of each
  variant resampled independently, lies above 0: replicates; below 0: does not; else inconclusive.
- ``similar`` (A is a viable alternative to B): the interval holds 0 and both variants succeed in at
  least half their runs: replicates; it lies below 0: does not; else inconclusive.
- ``reliability`` (pre-training A fails where B always succeeds): B passed its success test in every
  run and A in fewer: replicates; A passed at least as often as B: does not; else inconclusive.
- ``never`` (no run of A reaches the environment's success score): no run did: replicates; else
  does not.

A claim needs at least two done runs per compared variant (one for ``never``); otherwise "not run".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import pandas as pd

from ncactl.env_facts import ENV_INFO
from ncactl.report.stats import difference_ci

__all__ = ["CLAIMS", "Claim", "beside_first", "claims_table", "VERDICT_RULE"]

Kind = Literal["greater", "similar", "reliability", "never"]


@dataclass(frozen=True)
class Claim:
    """One statement of the thesis and where ncactl checks it."""

    text: str
    source: str  # the thesis's table or figure
    experiment: str
    kind: Kind
    a: str  # the variant the claim is about
    b: str = ""  # the variant it is compared with (greater, similar, reliability)
    thesis: str = ""  # the thesis's numbers, as it gives them
    changed: str = ""  # what the runs behind it do differently since the first reproduction (CODE_VERSION 0.2.0)


_REGIME = "one persistent lattice per environment slot instead of learning lattices written back to the pool"
_LOOP = f"the DDQN loop (failure reward for +1 per step, gamma 0.99 for 0.95, {_REGIME}; docs/training-loop.md)"
_LUNAR_LOOP = f"the DDQN loop (gamma 0.99 for 0.95, {_REGIME}; docs/training-loop.md)"
_GATED = "explicit runs start only from a pre-training that passes the success test (docs/method.md section 3)"
_TARGET = "explicit-target, ours"  # the explicit objective that passes the success test (docs/method.md section 3)
_SUCCESS_TEST = ("the success test (xi inside the lattice, C(r) decaying, the lattice alive, the outputs seeing the "
                 "input) replaced the first reproduction's check of xi alone (above a floor, at most the lattice size)")


def _from_explicit_target(claim: Claim, a: str, b: str | None = None) -> Claim:
    """``claim`` checked again on runs that start from explicit-target (ours), the explicit objective
    that passes the success test; ``a`` (and ``b``, else the claim's own) are its variants there."""
    return replace(claim, text=f"{claim.text} ({_TARGET})", a=a, b=claim.b if b is None else b, changed="")


_TABLE4 = Claim("Explicit criticality pre-training beats implicit", "Table IV", "table4", "greater",
                "explicit", "implicit", "1364 vs 1198", f"{_LOOP}; {_GATED}")
_TABLE5 = Claim("The evolution strategy is a viable alternative to DDQN", "Table V", "table5", "similar",
                "es", "ddqn", "1308 vs 1364", f"{_LOOP}; {_GATED}")
_LUNAR_DDQN = Claim("On LunarLander, DDQN never reaches a score of 200", "Fig. 19", "lunarlander", "never",
                    "ddqn", thesis="no run", changed=f"{_LUNAR_LOOP}; {_GATED}")
_LUNAR_ES = Claim("On LunarLander, the evolution strategy improves but never reaches 200", "Fig. 20", "lunarlander",
                  "never", "es", thesis="no run", changed=_GATED)

CLAIMS: tuple[Claim, ...] = (
    Claim("The new architecture trains better than the old one", "Table I", "table1", "greater",
          "new", "old", "750 vs 52", _LOOP),
    Claim("Removing the pre-process hurts", "Table II", "table2", "greater",
          "new", "new-no-pre-process", "750 vs 194", _LOOP),
    Claim("Removing the post-process hurts", "Table II", "table2", "greater",
          "new", "new-no-post-process", "750 vs 50", _LOOP),
    Claim("The post-process matters more than the pre-process", "Table II", "table2", "greater",
          "new-no-pre-process", "new-no-post-process", "194 vs 50", _LOOP),
    Claim("Implicit criticality pre-training beats standard pre-training", "Table III", "table3", "greater",
          "implicit", "standard", "1198 vs 750", _LOOP),
    _TABLE4,
    _from_explicit_target(_TABLE4, "explicit-target"),
    Claim("Explicit pre-training is prone to failure; implicit always succeeds", "Sections V-VI", "pretraining",
          "reliability", "explicit", "implicit", "no rate given", _SUCCESS_TEST),
    _TABLE5,
    _from_explicit_target(_TABLE5, "es-explicit-target", "ddqn-explicit-target"),
    _LUNAR_DDQN,
    _from_explicit_target(_LUNAR_DDQN, "ddqn-explicit-target"),
    _LUNAR_ES,
    _from_explicit_target(_LUNAR_ES, "es-explicit-target"),
    Claim("A larger lattice would let the NCA find a LunarLander policy (the thesis's conjecture, not tested there)",
          "Discussion of Fig. 20", "lunarlander-large", "greater", "ddqn-explicit-target-steps32",
          "ddqn-explicit-target-10x10", thesis="not tested"),
)
"""The thesis's claims; a claim about explicit pre-training is checked twice: from the thesis's explicit
objective (gated, its rows fail where no attempt passes) and from explicit-target, which passes."""

VERDICT_RULE = (
    "Verdict: for 'A beats B', the 95% percentile bootstrap interval of the difference of the two "
    "averages (runs resampled per variant, {n_boot} resamples, seed {seed}) above 0 replicates, below 0 "
    "does not, across 0 is inconclusive; 'viable alternative' replicates when the interval holds 0 and "
    "both succeed in at least half their runs; 'prone to failure' compares pre-training success rates; "
    "'never reaches' counts runs whose best validation reached the success score. Fewer than two done "
    "runs of a compared variant: not run. Runs of a compared variant stored as failed are counted beside the "
    "numbers, with why (for an explicit row: no pre-training attempt passed the success test)."
)


def claims_table(summaries: pd.DataFrame, *, n_boot: int = 2000, seed: int = 0,
                 claims: tuple[Claim, ...] = CLAIMS) -> pd.DataFrame:
    """One row per claim: claim, thesis, ours, verdict, source (the table behind it).

    Args:
        summaries: one row per current run (experiment, variant, status, mean_score, max_score,
            success, env, pretrain_succeeded where stored).
    """
    rows = []
    for claim in claims:
        mine = summaries[summaries["experiment"] == claim.experiment] if len(summaries) else summaries
        runs = mine[mine["status"] == "done"] if len(mine) else mine
        ours, verdict = _CHECKS[claim.kind](claim, runs, n_boot, seed)
        ours += _failures(claim, mine[mine["status"] == "failed"] if len(mine) else mine)
        rows.append({"claim": claim.text, "thesis": claim.thesis, "ours (95% CI)": ours, "verdict": verdict,
                     "source": f"{claim.source} (`{claim.experiment}`)"})
    return pd.DataFrame(rows, columns=["claim", "thesis", "ours (95% CI)", "verdict", "source"])


GATE_FAILURE = "PretrainingFailed"
"""The reason's prefix of a run stored as failed because no pre-training attempt passed (docs/method.md section 3)."""


def _failures(claim: Claim, failed: pd.DataFrame) -> str:
    """" (a: 3 failed, no pre-training attempt passed the success test)", each cause counted
    ("2 failed, ...; 1 failed, TrainingDiverged"), or "" when no compared run failed."""
    parts = []
    why = failed["reason"] if "reason" in failed else pd.Series("", index=failed.index)
    for variant in dict.fromkeys(v for v in (claim.a, claim.b) if v):
        reasons = why[failed["variant"] == variant].fillna("").astype(str) if len(failed) else pd.Series(dtype=str)
        causes = reasons.map(lambda r: "no pre-training attempt passed the success test" if r.startswith(GATE_FAILURE)
                             else r.split(":", 1)[0].strip() or "no reason stored")
        if len(causes):
            parts.append(f"{variant}: " + "; ".join(f"{n} failed, {cause}" for cause, n in causes.value_counts(sort=False).items()))
    return f" ({'; '.join(parts)})" if parts else ""


def beside_first(table: pd.DataFrame, first: pd.DataFrame, claims: tuple[Claim, ...] = CLAIMS) -> pd.DataFrame:
    """``table`` (:func:`claims_table`) with the first reproduction's verdict beside each claim's, and,
    where both ran and the verdicts differ, what the runs behind the claim now do differently.

    Args:
        first: the first reproduction's claims (claim, verdict, ours (95% CI), code_version), as
            :mod:`ncactl.commands.first_reproduction` freezes them.
    """
    version = str(first["code_version"].iloc[0]) if len(first) else "?"
    column = f"first reproduction ({version})"
    earlier = {claim: (verdict, str(ours).split(" (")[0])
               for claim, verdict, ours in zip(first["claim"], first["verdict"], first["ours (95% CI)"], strict=True)}
    changed = {claim.text: claim.changed for claim in claims}
    out = table.copy()
    firsts, whys = [], []
    for row in table.itertuples(index=False):
        verdict, numbers = earlier.get(row.claim, ("-", ""))
        firsts.append(f"{verdict}: {numbers}" if numbers else verdict)
        ran = "not run" not in (verdict, row.verdict) and verdict != "-"
        whys.append(changed.get(row.claim, "") if ran and verdict != row.verdict else "")
    out.insert(out.columns.get_loc("source"), column, firsts)
    out.insert(out.columns.get_loc("source"), "why they differ", whys)
    return out


def _scores(runs: pd.DataFrame, variant: str, column: str = "mean_score") -> np.ndarray:
    if not len(runs) or column not in runs:
        return np.array([])
    values = pd.to_numeric(runs.loc[runs["variant"] == variant, column], errors="coerce").to_numpy(float)
    return values[np.isfinite(values)]


def _compared(claim: Claim, runs: pd.DataFrame, n_boot: int, seed: int) -> tuple[str, tuple[float, float] | None]:
    """The two averages and their difference's interval as text, and the interval (None: not run)."""
    a, b = _scores(runs, claim.a), _scores(runs, claim.b)
    if a.size < 2 or b.size < 2:
        return f"{a.size} and {b.size} done runs", None
    diff, low, high = difference_ci(a, b, n_boot, seed)
    return (f"{a.mean():.0f} vs {b.mean():.0f} ({a.size} and {b.size} runs): "
            f"difference {diff:+.0f} ({low:+.0f} to {high:+.0f})"), (low, high)


def _greater(claim: Claim, runs: pd.DataFrame, n_boot: int, seed: int) -> tuple[str, str]:
    text, interval = _compared(claim, runs, n_boot, seed)
    if interval is None:
        return text, "not run"
    low, high = interval
    return text, "replicates" if low > 0 else "does not" if high < 0 else "inconclusive"


def _similar(claim: Claim, runs: pd.DataFrame, n_boot: int, seed: int) -> tuple[str, str]:
    text, interval = _compared(claim, runs, n_boot, seed)
    if interval is None:
        return text, "not run"
    low, high = interval
    rates = [_scores(runs, v, "success").mean() for v in (claim.a, claim.b)]
    text += f"; success {rates[0]:.0%} vs {rates[1]:.0%}"
    if high < 0:
        return text, "does not"
    return text, "replicates" if low <= 0 and min(rates) >= 0.5 else "inconclusive"


def _reliability(claim: Claim, runs: pd.DataFrame, n_boot: int, seed: int) -> tuple[str, str]:
    a, b = _scores(runs, claim.a, "pretrain_succeeded"), _scores(runs, claim.b, "pretrain_succeeded")
    if a.size < 2 or b.size < 2:
        return f"{a.size} and {b.size} pre-trainings judged", "not run"
    text = f"success test passed: {a.mean():.0%} vs {b.mean():.0%} ({a.size} and {b.size} runs)"
    if a.mean() >= b.mean():
        return text, "does not"
    return text, "replicates" if b.mean() == 1.0 else "inconclusive"


def _never(claim: Claim, runs: pd.DataFrame, n_boot: int, seed: int) -> tuple[str, str]:
    best = _scores(runs, claim.a, "max_score")
    if best.size == 0:
        return "0 done runs", "not run"
    env = runs["env"].iloc[0] if "env" in runs and len(runs) else ""
    threshold = ENV_INFO[env].success_high if env in ENV_INFO else math.inf
    reached = int((best >= threshold).sum())
    text = f"{reached} of {best.size} runs reached {threshold:g} (best {best.max():.0f})"
    return text, "replicates" if reached == 0 else "does not"


_CHECKS = {"greater": _greater, "similar": _similar, "reliability": _reliability, "never": _never}
