"""Regenerate the README's performance table from ``results/bench/latest.json`` (``make bench``).

    python -m benchmarks.readme [--json results/bench/latest.json] [--readme README.md]

The table sits between the markers ``<!-- bench:begin -->`` and ``<!-- bench:end -->``: one row
per goal row of the file (name, measured value or ratio, goal, met) and the informational rows
named in ``SHOWN``, then a line saying which machine and load the figures come from.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchmarks.harness import fmt
from ncactl.report.splice import splice

ROOT = Path(__file__).resolve().parent.parent
SHOWN = ("matmul_peak_fp32_1thread", "ddqn_step_peak_fraction", "validation_vs_v020", "nca_fwd_b256_peak_fraction",
         "reproduce_machine_hours_as_measured", "reproduce_machine_hours_long_validation")


def measured(row: dict) -> str:
    if row.get("ratio") is not None:
        unit = "" if row.get("unit") in ("x",) else f" ({fmt(row['value'])} {row['unit']} vs {fmt(row['reference'])})"
        return f"{fmt(row['ratio'])}x{unit}" if row.get("goal_on", "ratio") == "ratio" else fmt(row["ratio"])
    return f"{fmt(row['value'])} {row['unit']}"


def render(data: dict) -> str:
    lines = ["| row | measured | goal | met |", "|---|---|---|---|"]
    for name, row in data.items():
        if name.startswith("_") or "/" in name or (row.get("goal") is None and name not in SHOWN):
            continue
        goal = "-" if row.get("goal") is None else f"{row['goal_op']} {fmt(row['goal'])}"
        met = "-" if row.get("met") is None else ("yes" if row["met"] else "no")
        lines.append(f"| `{name}` | {measured(row)} | {goal} | {met} |")
    machine = data.get("_machine", {})
    busy = machine.get("other_cores_busy_at_start")
    lines.append("")
    lines.append(f"From `results/bench/latest.json`: {machine.get('cpu', '?')}, {machine.get('cores', '?')} cores, "
                 f"torch {machine.get('torch', '?')}, one thread, {machine.get('date', '?')}; other processes kept "
                 f"{fmt(busy)} cores busy at the start of the run" + (" (a loaded machine: ratios are side by side "
                 "in one run, absolute times are inflated)" if busy and busy > 0.25 else "") + ".")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=ROOT / "results" / "bench" / "latest.json")
    parser.add_argument("--readme", type=Path, default=ROOT / "README.md")
    args = parser.parse_args(argv)
    try:
        splice(args.readme, "bench", render(json.loads(args.json.read_text())))
    except ValueError as error:
        raise SystemExit(f"{args.readme}: {error} to fill") from error
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
