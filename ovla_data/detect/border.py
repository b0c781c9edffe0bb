"""The offline detector: whatever does not look like the image's border is the object.

For one object on a plain table or backdrop (phone captures, sim renders). The background is
modelled by a few colour clusters of the image's border (Lab, lightness down-weighted so soft
shadows count less); every pixel's distance to the nearest cluster is thresholded with Otsu,
cleaned with morphology, and the large connected components become candidates: each large
component and, when there are several, their union. It cannot tell objects apart, so every
query gets the same candidates, scored by contrast and centrality, and it flags its own
failures in ``Detections.extra["flags"]``: a component touching the border, a foreground
under 1% or over 60% of the image.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ovla_data.detect.base import DetectionRequest, Detections, Detector, DetectorError


class BorderDetector(Detector):
    """Background-from-border segmentation; no weights, no network.

    ``border_frac`` is the strip width sampled as background (fraction of the shorter side),
    ``clusters`` how many background colours to fit, ``min_component`` the smallest component
    kept (fraction of the image area), ``work_side`` the longest side it works at (pixels).
    A border colour cluster with under ``min_cluster_share`` of the border's pixels is taken for
    an object cut by the image edge, not background.
    """

    name = "border"
    model_id = "border-v1"

    def __init__(self, *, border_frac: float = 0.04, clusters: int = 4,
                 min_component: float = 0.002, work_side: int = 320,
                 lightness_weight: float = 0.1, max_candidates: int = 5,
                 min_cluster_share: float = 0.08, **_: Any) -> None:
        if not 0 < border_frac < 0.5:
            raise DetectorError(f"border_frac must be in (0, 0.5), got {border_frac}")
        if clusters < 1 or work_side < 32 or max_candidates < 1:
            raise DetectorError("clusters, max_candidates >= 1 and work_side >= 32 pixels")
        self.border_frac = border_frac
        self.clusters = clusters
        self.min_component = min_component
        self.work_side = work_side
        self.lightness_weight = lightness_weight
        self.max_candidates = max_candidates
        self.min_cluster_share = min_cluster_share

    def settings(self) -> dict[str, Any]:
        return {"border_frac": self.border_frac, "clusters": self.clusters,
                "min_component": self.min_component, "work_side": self.work_side,
                "lightness_weight": self.lightness_weight,
                "min_cluster_share": self.min_cluster_share}

    def detect(self, requests: Sequence[DetectionRequest]) -> list[Detections]:
        return [self._detect_one(r) for r in requests]

    def foreground(self, image: np.ndarray) -> tuple[np.ndarray, float]:
        """The foreground mask at working resolution and the Otsu contrast (0-1)."""
        import cv2

        h, w = image.shape[:2]
        scale = min(1.0, self.work_side / max(h, w))
        small = cv2.resize(image, (max(1, round(w * scale)), max(1, round(h * scale))),
                           interpolation=cv2.INTER_AREA) if scale < 1 else image
        lab = cv2.cvtColor(np.ascontiguousarray(small), cv2.COLOR_RGB2LAB).astype(np.float32)
        lab[..., 0] *= self.lightness_weight
        sh, sw = lab.shape[:2]
        strip = max(1, round(min(sh, sw) * self.border_frac))
        border = np.concatenate([lab[:strip].reshape(-1, 3), lab[-strip:].reshape(-1, 3),
                                 lab[:, :strip].reshape(-1, 3), lab[:, -strip:].reshape(-1, 3)])
        k = min(self.clusters, len(border))
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
        cv2.setRNGSeed(0)
        _, labels, centres = cv2.kmeans(border, k, None, criteria, 2, cv2.KMEANS_PP_CENTERS)
        share = np.bincount(labels.reshape(-1), minlength=k) / len(labels)
        if (share >= self.min_cluster_share).any():
            centres = centres[share >= self.min_cluster_share]
            border = border[share[labels.reshape(-1)] >= self.min_cluster_share]
        pixels = lab.reshape(-1, 1, 3)
        distance = np.sqrt(((pixels - centres[None]) ** 2).sum(axis=2)).min(axis=1)
        distance = distance.reshape(sh, sw)
        border_distance = np.sqrt(((border[:, None] - centres[None]) ** 2).sum(axis=2)).min(1)
        floor = float(np.percentile(border_distance, 99))
        top = float(distance.max())
        if top <= floor + 1e-6:
            return np.zeros((sh, sw), dtype=bool), 0.0
        scaled = np.clip((distance - floor) / (top - floor) * 255, 0, 255).astype(np.uint8)
        threshold, mask = cv2.threshold(scaled, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        size = max(3, round(min(sh, sw) * 0.01) | 1)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
        inside = scaled[mask > 0]
        contrast = float(inside.mean() / 255) if inside.size else 0.0
        return mask > 0, contrast

    def _detect_one(self, request: DetectionRequest) -> Detections:
        import cv2

        h, w = request.height, request.width
        mask, contrast = self.foreground(request.image)
        sh, sw = mask.shape
        sx, sy = w / sw, h / sh
        count, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), 8)
        area_total = sh * sw
        components = [stats[i] for i in range(1, count)
                      if stats[i, cv2.CC_STAT_AREA] >= self.min_component * area_total]
        flags: list[str] = []
        if not components:
            return Detections(np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype=np.int64),
                              {"flags": ["no_foreground"]})
        boxes, scores = [], []
        for x, y, cw, ch, area in components:
            box = np.array([x, y, x + cw, y + ch], dtype=np.float64)
            centre = np.array([(box[0] + box[2]) / 2 / sw, (box[1] + box[3]) / 2 / sh])
            centrality = 1.0 - min(1.0, float(np.linalg.norm(centre - 0.5)) / 0.7071)
            share = area / area_total
            boxes.append(box)
            scores.append(float(np.clip(0.35 * contrast + 0.45 * centrality
                                        + 0.2 * min(1.0, share / 0.05), 0, 1)))
        if len(components) > 1:
            union = np.array([min(b[0] for b in boxes), min(b[1] for b in boxes),
                              max(b[2] for b in boxes), max(b[3] for b in boxes)])
            boxes.append(union)
            scores.append(float(min(scores) * 0.9))
        order = np.argsort(-np.asarray(scores), kind="stable")[: self.max_candidates]
        xyxy = np.asarray(boxes)[order] * [sx, sy, sx, sy]
        chosen = np.asarray(boxes)[order[0]]
        if chosen[0] <= 0 or chosen[1] <= 0 or chosen[2] >= sw or chosen[3] >= sh:
            flags.append("touches_border")
        foreground_share = float(mask.mean())
        if foreground_share < 0.01:
            flags.append("foreground_under_1pct")
        if foreground_share > 0.60:
            flags.append("foreground_over_60pct")
        n = len(order)
        per_query = [
            Detections(xyxy, np.asarray(scores)[order], np.full(n, q), {"flags": flags})
            for q in range(len(request.queries))
        ]
        merged = Detections(
            np.concatenate([d.xyxy for d in per_query]),
            np.concatenate([d.scores for d in per_query]),
            np.concatenate([d.query_ids for d in per_query]),
            {"flags": flags, "foreground_share": foreground_share, "contrast": contrast},
        )
        return merged.clipped(w, h).sorted()
