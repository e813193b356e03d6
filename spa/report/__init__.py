"""The human-readable output of ``spa evaluate``: tables, PNG plots and the markdown report."""

from spa.report.markdown import write_report
from spa.report.plots import write_plots
from spa.report.tables import format_table

__all__ = ["format_table", "write_plots", "write_report"]
