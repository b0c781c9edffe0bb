"""Reports on a shard set: a contact sheet of its boxes (preview) and its numbers (stats).

Examples:
    >>> from ovla_data.report import compute_stats, render_preview, write_stats
    >>> render_preview("data/annotated", "sheet.png", objects=["apple"], per_object=6)
    >>> write_stats(compute_stats("data/annotated"), "data/stats")
"""

from ovla_data.report._rows import check_reportable
from ovla_data.report.errors import ReportError
from ovla_data.report.preview import PreviewCell, PreviewResult, render_preview, sheet_size
from ovla_data.report.stats import (
    BoxStats,
    Distribution,
    Histogram,
    ScoreStats,
    ShardSetStats,
    Summary,
    check_stats_out,
    compute_stats,
    stats_plots,
    write_stats,
)

__all__ = [
    "BoxStats",
    "Distribution",
    "Histogram",
    "PreviewCell",
    "PreviewResult",
    "ReportError",
    "ScoreStats",
    "ShardSetStats",
    "Summary",
    "check_reportable",
    "check_stats_out",
    "compute_stats",
    "render_preview",
    "sheet_size",
    "stats_plots",
    "write_stats",
]
