"""Review: a person verifies and corrects every box the detector proposed.

The terminal takes the decisions and Rerun shows them (nothing done in a Rerun viewer comes
back to Python). Modules: ``queue`` (which rows, in which order, spot checks), ``log`` (the
append-only, fsynced corrections log), ``viewer`` (the Rerun display), ``session`` (the loop
and the scripted deciders), ``apply`` (the REVIEWED shard set), ``interchange`` (COCO and CSV
export and import for batch work in other tools).

Examples:
    >>> from ovla_data.review import review, QueueSpec
    >>> review("data/annotated", "data/reviewed", scripted="truth")   # doctest: +SKIP
"""

from ovla_data.review.apply import ApplySummary, apply_decisions
from ovla_data.review.errors import CommandError, CorrectionsLogError, ReviewError
from ovla_data.review.log import CorrectionsLog, default_log_path, final_decisions
from ovla_data.review.queue import QueueItem, QueueSpec, build_queue
from ovla_data.review.session import ReviewRun, ReviewSession, SessionSummary, review

__all__ = [
    "ApplySummary", "CommandError", "CorrectionsLog", "CorrectionsLogError", "QueueItem",
    "QueueSpec", "ReviewError", "ReviewRun", "ReviewSession", "SessionSummary",
    "apply_decisions", "build_queue", "default_log_path", "final_decisions", "review",
]
