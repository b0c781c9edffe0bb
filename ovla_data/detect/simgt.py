"""Ground truth as a detector: the sim rows' exact boxes, optionally degraded.

For tests and for measuring review tools: with ``noise_px`` the box edges move by seeded
Gaussian noise, with ``miss_rate`` a share of images gets no detection, so the review queue
and eval can be checked against a detector whose errors are known exactly.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from ovla_data.detect.base import DetectionRequest, Detections, Detector, DetectorError


class SimTruthDetector(Detector):
    """Answers each request from ``meta["truth"]`` (a SimTruth or its dict), score 1.0.

    ``which`` is ``modal`` (the visible box) or ``amodal``; ``noise_px`` the standard deviation
    of each edge's noise in pixels; ``miss_rate`` the share of misses; ``seed`` fixes both.
    """

    name = "sim-gt"
    model_id = "sim-ground-truth"

    def __init__(self, *, which: str = "modal", noise_px: float = 0.0, miss_rate: float = 0.0,
                 seed: int = 0, **_: Any) -> None:
        if which not in ("modal", "amodal"):
            raise DetectorError(f"sim-gt which must be modal or amodal, got {which!r}")
        if noise_px < 0 or not 0 <= miss_rate <= 1:
            raise DetectorError("sim-gt noise_px must be >= 0 and miss_rate in [0, 1]")
        self.which, self.noise_px, self.miss_rate, self.seed = which, noise_px, miss_rate, seed

    def settings(self) -> dict[str, Any]:
        return {"which": self.which, "noise_px": self.noise_px, "miss_rate": self.miss_rate,
                "seed": self.seed}

    def detect(self, requests: Sequence[DetectionRequest]) -> list[Detections]:
        return [self._one(r) for r in requests]

    def _one(self, request: DetectionRequest) -> Detections:
        truth = request.meta.get("truth")
        if truth is None:
            raise DetectorError("sim-gt needs rows with sim ground truth (capture sim output)")
        if not isinstance(truth, dict):
            truth = truth.model_dump()
        box = truth.get(self.which)
        name = truth.get("object")
        if box is None or name not in request.queries:
            return Detections.empty()
        key = f"{self.seed}:{request.meta.get('sample_id', '')}".encode()
        rng = np.random.default_rng(int.from_bytes(hashlib.sha256(key).digest()[:8], "little"))
        if rng.random() < self.miss_rate:
            return Detections.empty()
        xyxy = np.array([box["x1"], box["y1"], box["x2"], box["y2"]], dtype=np.float64)
        xyxy = xyxy + rng.normal(0, self.noise_px, 4) if self.noise_px else xyxy
        return Detections(xyxy[None], [1.0], [request.queries.index(name)]).clipped(
            request.width, request.height)
