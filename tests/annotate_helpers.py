"""A test backend that logs every call to a file (so calls are counted across processes)."""

from __future__ import annotations

import os
from pathlib import Path

from ovla_data.detect.base import Detections, Detector
from ovla_data.detect.simgt import SimTruthDetector


class CountingDetector(Detector):
    """Sim ground truth, logging one line per image to ``log``; fails on ``fail_on`` while
    the file ``fail_flag`` exists (a run killed mid-way)."""

    name = "counting"
    model_id = "counting-v1"

    def __init__(self, *, log: str, fail_on: str | None = None, fail_flag: str | None = None,
                 score: float = 0.9, **_):
        self.log, self.fail_on, self.fail_flag, self.score = log, fail_on, fail_flag, score
        self.inner = SimTruthDetector()

    def settings(self):
        return {"score": self.score}

    def detect(self, requests):
        with open(self.log, "a") as f:
            for r in requests:
                f.write(r.meta["sample_id"] + "\n")
        for r in requests:
            if r.meta["sample_id"] == self.fail_on and self.fail_flag and \
                    os.path.exists(self.fail_flag):
                raise RuntimeError("killed")
        out = []
        for d in self.inner.detect(requests):
            out.append(Detections(d.xyxy, [self.score] * len(d), d.query_ids))
        return out


def calls(log: str | Path) -> list[str]:
    path = Path(log)
    return path.read_text().split() if path.exists() else []


class ShiftedCameraDetector(Detector):
    """Sim ground truth, with the boxes of camera ``camera`` moved down by ``shift`` box
    heights (a detector that boxes the wrong thing in one view)."""

    name = "shifted-camera"
    model_id = "shifted-camera-v1"

    def __init__(self, *, camera: str = "left", shift: float = 2.0, **_):
        self.camera, self.shift = camera, shift
        self.inner = SimTruthDetector()

    def settings(self):
        return {"camera": self.camera, "shift": self.shift}

    def detect(self, requests):
        out = []
        for request, found in zip(requests, self.inner.detect(requests), strict=True):
            if request.meta.get("camera") == self.camera and len(found):
                xyxy = found.xyxy.copy()
                xyxy[:, [1, 3]] += self.shift * (xyxy[:, 3] - xyxy[:, 1])[:, None]
                found = Detections(xyxy, found.scores, found.query_ids).clipped(
                    request.width, request.height)
            out.append(found)
        return out
