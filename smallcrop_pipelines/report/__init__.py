"""The season report (CONTRACTS.md §6 ``OUT/report.html``; thesis §5.3, Figs. 5.12–5.16, Tables 5.1–5.3).

Pure: pandas, numpy and matplotlib (Agg, no ``pyplot``); no Dagster import. The asset
``season_report`` (:mod:`smallcrop_pipelines.assets.report`) and ``smallcrop report`` call
:func:`read_report_data` and :func:`write_report`.

* :mod:`~smallcrop_pipelines.report.data` — the input tables, normalised (:class:`ReportData`);
* :mod:`~smallcrop_pipelines.report.tables` — the computed tables and the least-squares line fit;
* :mod:`~smallcrop_pipelines.report.figures` — the PNG figures;
* :mod:`~smallcrop_pipelines.report.html` — the page and the atomic writing.
"""

from smallcrop_pipelines.report.data import REPORT_TABLES, ReportData, read_report_data, report_data
from smallcrop_pipelines.report.figures import ReportFigure, all_figures
from smallcrop_pipelines.report.html import REPORT_NAME, ReportResult, render_html, write_report
from smallcrop_pipelines.report.tables import LineFit, line_fit

__all__ = [
    "REPORT_NAME",
    "REPORT_TABLES",
    "LineFit",
    "ReportData",
    "ReportFigure",
    "ReportResult",
    "all_figures",
    "line_fit",
    "read_report_data",
    "render_html",
    "report_data",
    "write_report",
]
