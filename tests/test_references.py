"""Every file the help, experiments.yaml, the README, the docs and the report cite is in the repository (issue 24)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CITING = [ROOT / "README.md", ROOT / "experiments.yaml", ROOT / "Makefile", *sorted((ROOT / "docs").glob("*.md")),
          *sorted((ROOT / "ncactl").rglob("*.py")), *sorted((ROOT / "benchmarks").glob("*.py"))]
CITED = re.compile(r"(?<![\w{<>/.-])((?:[\w.-]+/)*[\w-]+\.(?:md|py|yaml|json))\b")
# names that are patterns or per-report outputs, not files of the repository
GENERATED = {"REPORT.md", "FINDINGS.md", "name.md", "latest.json", "manifest.json", "mlflow.json", "spec.json",
             "info.json", "args.json", "claims.md"}
EXTERNAL = {"NCA_DQN.py", "dqn.py"}  # Variengien's controller, cited by docs/learning-audit.md as his repository's files


def citations() -> list[tuple[Path, str]]:
    found = []
    for path in CITING:
        for name in CITED.findall(path.read_text(encoding="utf-8")):
            found.append((path, name))
    return found


def resolves(citing: Path, name: str) -> bool:
    if "/" not in name:
        return name in GENERATED | EXTERNAL or any((folder / name).is_file() for folder in
                                                   (ROOT, ROOT / "docs", citing.parent, ROOT / "ncactl", ROOT / "tests"))
    return any((base / name).exists() for base in (ROOT, citing.parent, ROOT / "results")) or name.startswith("results/runs/")


def test_the_scan_finds_the_citations_it_must_check() -> None:
    names = {name for _, name in citations()}
    assert {"docs/method.md", "docs/training-loop.md", "experiments.yaml"} <= names


@pytest.mark.parametrize("citing, name", citations(), ids=lambda v: v.name if isinstance(v, Path) else v)
def test_a_cited_file_exists(citing: Path, name: str) -> None:
    assert resolves(citing, name), f"{citing.relative_to(ROOT)} cites {name}, which is not in the repository"
