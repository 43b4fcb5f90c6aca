"""The report: tables, figures and REPORT.md from the result store's DataFrames.

Reads only DataFrames (built from Parquet by the store); never imports torch or any other
ncactl module but the torch-free ``ncactl.env_facts`` (score thresholds and units).
"""

from ncactl.report.document import write_report
from ncactl.report.paper import paper_row
from ncactl.report.stats import CI, bootstrap_band, bootstrap_ci, iqm, percent
from ncactl.report.tables import experiment_table, write_table

__all__ = [
    "CI",
    "bootstrap_band",
    "bootstrap_ci",
    "experiment_table",
    "iqm",
    "paper_row",
    "percent",
    "write_report",
    "write_table",
]
