"""The errors of the report commands (one-line messages; the CLI exits 2 on them)."""

from __future__ import annotations

from ovla_data.errors import OvlaError


class ReportError(OvlaError):
    """A preview or stats run that cannot run as asked: bad options, nothing selected."""
