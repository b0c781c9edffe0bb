"""What preview and stats read from a row: its status, chosen score, box and image size.

Rows are the plain dicts of a column projection (``ShardReader.iter_rows(columns=...)``), so
no image bytes are read to select or count.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, get_args

from ovla_data.records import AnnotationStatus
from ovla_data.report.errors import ReportError
from ovla_data.shards import ShardReader

STATUSES: tuple[str, ...] = get_args(AnnotationStatus)
"""Every review status a row can have; rows without a status column count as ``captured``."""


def check_reportable(reader: ShardReader) -> None:
    """Refuse shard sets that are neither image nor robot-step sets (e.g. mixed samples)."""
    if reader.kind not in ("image", "robot_step"):
        raise ReportError(
            f"{reader.directory} is a {reader.kind} set ({reader.manifest.row_model} rows); "
            "preview and stats read image and robot-step shard sets")


def is_robot(reader: ShardReader) -> bool:
    return reader.kind == "robot_step"


def parse_statuses(statuses: Sequence[str] | None) -> tuple[str, ...]:
    """Normalise ``--status`` values (``needs-review`` -> ``needs_review``); unknown ones fail."""
    parsed = []
    for status in statuses or ():
        name = status.strip().replace("-", "_")
        if name not in STATUSES:
            raise ReportError(f"unknown status {status!r}: use one of {', '.join(STATUSES)}")
        parsed.append(name)
    return tuple(dict.fromkeys(parsed))


def status_of(row: dict) -> str:
    return row.get("status") or "captured"


def same_box(a: dict | None, b: dict | None, tol: float = 1e-6) -> bool:
    if a is None or b is None:
        return False
    return all(abs(float(a[k]) - float(b[k])) <= tol for k in ("x1", "y1", "x2", "y2"))


def chosen_score(row: dict) -> float | None:
    """The score of the row's chosen box: its provenance's, else the candidate it equals.

    A box a person drew (no candidate equals it) has no score.
    """
    provenance = row.get("provenance")
    if provenance and provenance.get("score") is not None:
        return float(provenance["score"])
    box = row.get("box")
    for candidate in row.get("candidates") or ():
        if same_box(candidate["box"], box):
            return float(candidate["score"])
    return None


def camera_index(row: dict) -> int:
    """Robot steps: index of the annotated camera in the aligned lists (else the first)."""
    cameras = row.get("cameras") or []
    camera = row.get("annotated_camera")
    return cameras.index(camera) if camera in cameras else 0


def image_size(row: dict, robot: bool) -> tuple[int, int]:
    """(width, height) in pixels of the image a row's boxes are on."""
    if robot:
        i = camera_index(row)
        return int(row["widths"][i]), int(row["heights"][i])
    return int(row["width"]), int(row["height"])


def truth_box(row: dict, robot: bool) -> dict | None:
    """The sim ground truth's visible (modal) box of the annotated image, if any."""
    truth: Any = row.get("truth")
    if robot:
        if not truth:
            return None
        i = camera_index(row)
        truth = truth[i] if i < len(truth) else None
    return (truth or {}).get("modal")


def label(value: str | None) -> str:
    """A count key: None (no object parsed, no camera) becomes ``-``."""
    return "-" if value in (None, "") else str(value)
