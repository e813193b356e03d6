"""The human-readable output of ``spa evaluate``: tables (``tables.format_table``), PNG plots
(``plots.write_plots``) and the markdown report (``markdown.write_report``). Nothing is imported here, so
that ``spa --help`` can read the option wording of :func:`spa.report.tables.association` quickly."""
