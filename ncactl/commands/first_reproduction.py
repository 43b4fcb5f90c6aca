"""The first reproduction's claim verdicts (CODE_VERSION 0.2.0), frozen from git history.

The store holds only runs of the current code, so the verdicts of the first full reproduction
(179 runs, complete at commit ``FIRST_COMMIT``) are computed once, by today's claim rules
(:mod:`ncactl.report.claims`), from the manifests committed at that commit (their summaries as
0.2.0 stored them: the reliability claim reads its ``pretrain_succeeded``, 0.2.0's check of xi
alone, not today's success test), and kept in
``<results>/first-reproduction/claims.csv``; ``ncactl report`` shows them beside the current
verdicts. Rerun (same bytes: the bootstrap is seeded)::

    python -m ncactl.commands.first_reproduction [--results results] [--commit FIRST_COMMIT]
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import pandas as pd

from ncactl.report.claims import claims_table
from ncactl.store import Store, summary_row

FIRST_COMMIT = "a424d25860820482fce257df784b5a7cbe3023f4"
"""main's commit when the first reproduction's last run (lunarlander seed 9) was committed."""
FIRST_CODE_VERSION = "0.2.0"
COLUMNS = ["claim", "verdict", "ours (95% CI)", "code_version", "commit", "runs"]


def _git(repo: Path, *args: str, data: bytes | None = None) -> bytes:
    return subprocess.run(["git", "-C", str(repo), *args], input=data, capture_output=True, check=True).stdout


def manifests_at(repo: Path, commit: str, runs: str = "results/runs") -> list[dict]:
    """Every run manifest committed under ``runs`` at ``commit`` (read with one ``git cat-file --batch``)."""
    names = [n for n in _git(repo, "ls-tree", "-r", "--name-only", "--full-tree", commit, "--", runs).decode().splitlines()
             if n.endswith("/manifest.json")]
    out = _git(repo, "cat-file", "--batch", data="".join(f"{commit}:{n}\n" for n in names).encode())
    manifests, at = [], 0
    for _ in names:
        header_end = out.index(b"\n", at)
        size = int(out[at:header_end].split()[2])
        manifests.append(json.loads(out[header_end + 1:header_end + 1 + size]))
        at = header_end + 1 + size + 1
    return manifests


def summaries_of(manifests: list[dict], code_version: str) -> pd.DataFrame:
    """One row per run of ``code_version``, the columns :func:`ncactl.store.summaries` gives."""
    return pd.DataFrame([summary_row(m) for m in manifests if m.get("code_version") == code_version])


def first_claims(repo: Path, commit: str = FIRST_COMMIT, code_version: str = FIRST_CODE_VERSION) -> pd.DataFrame:
    """The claims table of the runs of ``code_version`` committed at ``commit``: claim, verdict, ours,
    with the commit, the code version and the number of runs behind it."""
    frame = summaries_of(manifests_at(repo, commit), code_version)
    if frame.empty:
        raise ValueError(f"no run of CODE_VERSION {code_version} is committed at {commit}")
    table = claims_table(frame)
    table["code_version"], table["commit"], table["runs"] = code_version, commit, len(frame)
    return table[COLUMNS]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("results"), help="results directory (default: results)")
    parser.add_argument("--commit", default=FIRST_COMMIT, help="the commit whose store holds the first reproduction")
    parser.add_argument("--repo", type=Path, default=Path("."), help="the git repository (default: .)")
    args = parser.parse_args(argv)
    try:
        table = first_claims(args.repo, args.commit)
    except (ValueError, subprocess.CalledProcessError) as error:
        raise SystemExit(f"nothing written: {error}") from error
    path = Store(args.results).write_first_reproduction_claims(table)
    print(f"{path}: {len(table)} claims from {table['runs'].iloc[0]} runs of CODE_VERSION {FIRST_CODE_VERSION} "
          f"at {args.commit[:7]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
