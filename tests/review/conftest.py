"""Fixtures of the review tests: a small annotated set and a scripted session runner."""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path

import pytest

from ovla_data.review.log import CorrectionsLog
from ovla_data.review.queue import QueueSpec, SampleLoader, build_queue
from ovla_data.review.session import LineDecider, ReviewSession
from ovla_data.shards import ShardReader

from review_rows import standard_rows, write_set


@pytest.fixture
def annotated(tmp_path) -> Path:
    return write_set(tmp_path / "annotated", standard_rows())


@pytest.fixture
def run_script(tmp_path) -> Callable[..., tuple]:
    """Run a scripted session over a set; returns (summary, log path, output text)."""

    def run(annotated: Path, script: str, *, spec: QueueSpec | None = None,
            log: Path | None = None, reviewer: str = "ana", viewer=None):
        log = log or tmp_path / "review.corrections.jsonl"
        reader = ShardReader(annotated)
        queue = build_queue(reader, spec or QueueSpec())
        out = io.StringIO()
        with CorrectionsLog(log, reviewer=reviewer) as opened:
            session = ReviewSession(queue, SampleLoader(reader, queue), opened,
                                    LineDecider(io.StringIO(script), "script", out=out),
                                    viewer=viewer, out=out)
            summary = session.run()
        return summary, log, out.getvalue()

    return run
