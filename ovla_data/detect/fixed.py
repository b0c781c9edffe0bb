"""Boxes from a JSON file, for tests and for importing another tool's detections.

The file maps ``sample_id`` to a list of ``{"box": [x1, y1, x2, y2], "score": s, "query": q}``
(pixel xyxy on the stored image); a sample that is not in the file gets no detection.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ovla_data.detect.base import DetectionRequest, Detections, Detector, DetectorError
from ovla_data.shards import sha256_file


class FixedDetector(Detector):
    name = "fixed"

    def __init__(self, *, boxes: str | Path | None = None, model: str | Path | None = None,
                 **_: Any) -> None:
        path = Path(boxes or model or "")
        if not path.is_file():
            raise DetectorError(f"the fixed detector needs a JSON file of boxes: {path} "
                                "not found (pass --model FILE)")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise DetectorError(f"{path} is not valid JSON: {err}") from None
        if not isinstance(data, dict):
            raise DetectorError(f"{path} must map sample ids to lists of boxes")
        self.entries = data
        self.model_id = str(path)
        self.revision = sha256_file(path)[:16]
        self.calls = 0

    def detect(self, requests: Sequence[DetectionRequest]) -> list[Detections]:
        self.calls += len(requests)
        return [self._one(r) for r in requests]

    def _one(self, request: DetectionRequest) -> Detections:
        sample_id = request.meta.get("sample_id")
        entries = self.entries.get(sample_id, [])
        xyxy, scores, ids = [], [], []
        for entry in entries:
            try:
                query = entry.get("query", request.queries[0])
                if query not in request.queries:
                    continue
                xyxy.append([float(v) for v in entry["box"]])
                scores.append(float(entry.get("score", 1.0)))
                ids.append(request.queries.index(query))
            except (KeyError, TypeError, ValueError, AttributeError):
                raise DetectorError(f"bad entry for sample {sample_id}: {entry!r}") from None
        if not xyxy:
            return Detections.empty()
        return Detections(np.asarray(xyxy), scores, ids).clipped(
            request.width, request.height).sorted()
