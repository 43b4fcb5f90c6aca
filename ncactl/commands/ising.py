"""``ncactl criticality ising``: simulate, store the data as Parquet, render Figs. 1-2."""

from __future__ import annotations

import pandas as pd

from ncactl import criticality
from ncactl.report.ising_figure import render_ising_figures
from ncactl.store import Store


def run_ising(store: Store, *, sizes: list[int], temperatures: list[float], equilibration: int, record: int,
              replicas: int, seed: int, console=None) -> tuple[list, dict[int, float]]:
    """Scan every lattice size; write ``<results>/ising/{scan,profiles}.parquet`` and the figures.

    Returns:
        (figure paths, {L: temperature of the peak of the median xi}).
    """
    store.ensure_writable()
    scans, profiles = [], []
    for size in sizes:
        if console is not None:
            console.print(f"Ising L = {size}: {len(temperatures)} temperatures x {replicas} replicas, "
                          f"{equilibration} + {record} sweeps")
        scan_rows, profile_rows = criticality.ising_study(
            size, temperatures, replicas=replicas, equilibration_sweeps=equilibration,
            record_sweeps=record, seed=seed)
        scans.append(pd.DataFrame(scan_rows))
        profiles.append(pd.DataFrame(profile_rows))
    scan, profile = pd.concat(scans, ignore_index=True), pd.concat(profiles, ignore_index=True)
    store.write_ising(scan, profile)
    figures = render_ising_figures(scan, profile, store.ising_figures_folder())
    medians = scan.groupby(["L", "temperature"])["xi"].median().reset_index()
    peaks = {int(L): float(group.loc[group["xi"].idxmax(), "temperature"]) for L, group in medians.groupby("L")}
    return figures, peaks
