"""The errors of the review stage (one-line messages; the CLI exits 2 on them)."""

from __future__ import annotations

from ovla_data.errors import OvlaError


class ReviewError(OvlaError):
    """A review that cannot run as asked: bad options, a bad decision, a locked log."""


class CorrectionsLogError(ReviewError):
    """A corrections log that cannot be read or written (a corrupt line, another writer)."""


class CommandError(ReviewError):
    """A decision that cannot be taken: unknown command, bad box, no such candidate."""
