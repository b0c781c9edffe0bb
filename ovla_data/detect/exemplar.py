"""Exemplar propagation: once a person accepted one box of an object, find it in its other photos.

Keypoints (SIFT; ORB where SIFT is unavailable) of each accepted crop are matched against the
image with Lowe's ratio test, and a RANSAC homography maps the crop's corners into the image;
the projected quadrilateral's bounds are the box and the inlier count gives the score. Works on
textured objects seen from nearby viewpoints (the phone-photo case); a plain object gets no
match, and says so in ``Detections.extra["flags"]`` so its row goes to review.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ovla_data.detect.base import DetectionRequest, Detections, Detector, DetectorError

REVIEWED_STATUSES = ("accepted", "corrected")


@dataclass(frozen=True)
class Exemplar:
    """One accepted crop's keypoints: points (N x 2, crop pixels), descriptors, crop size."""

    points: np.ndarray
    descriptors: np.ndarray
    width: int
    height: int


class ExemplarDetector(Detector):
    """Finds objects by matching the crops of their accepted boxes.

    ``exemplars`` is a reviewed (or annotated) shard set: rows whose status is accepted or
    corrected give their object's crops, at most ``per_object`` each. ``min_inliers`` is the
    fewest RANSAC inliers that count as a match; ``ratio`` is Lowe's ratio.
    """

    name = "exemplar"

    def __init__(self, *, exemplars: str | Path | None = None, per_object: int = 5,
                 min_inliers: int = 10, ratio: float = 0.75, feature: str = "sift",
                 max_side: int = 1024, **_: Any) -> None:
        if exemplars is None:
            raise DetectorError("the exemplar detector needs a reviewed shard set with "
                                "accepted boxes (exemplars=PATH)")
        if feature not in ("sift", "orb"):
            raise DetectorError(f"exemplar feature must be sift or orb, got {feature!r}")
        self.per_object, self.min_inliers, self.ratio = per_object, min_inliers, ratio
        self.max_side = max_side
        self.feature = feature if feature == "orb" or _has_sift() else "orb"
        self.model_id = str(exemplars)
        self.exemplars = self._load(Path(exemplars))
        self.revision = str(sum(len(v) for v in self.exemplars.values()))

    def settings(self) -> dict[str, Any]:
        return {"feature": self.feature, "per_object": self.per_object,
                "min_inliers": self.min_inliers, "ratio": self.ratio,
                "objects": sorted(self.exemplars)}

    def _extractor(self):
        import cv2

        if self.feature == "sift":
            return cv2.SIFT_create(nfeatures=2000)
        return cv2.ORB_create(nfeatures=2000)

    def _features(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        keypoints, descriptors = self._extractor().detectAndCompute(gray, None)
        points = np.array([k.pt for k in keypoints], dtype=np.float32).reshape(-1, 2)
        return points, descriptors

    def _load(self, path: Path) -> dict[str, list[Exemplar]]:
        import cv2

        from ovla_data.shards import ShardReader

        reader = ShardReader(path)
        if "status" not in reader.schema.names or reader.kind != "image":
            raise DetectorError(f"{path} is not a reviewed image shard set")
        found: dict[str, list[Exemplar]] = {}
        for row in reader.iter_rows(columns=["object", "image", "box", "status"]):
            if row["status"] not in REVIEWED_STATUSES or row["box"] is None:
                continue
            crops = found.setdefault(row["object"], [])
            if len(crops) >= self.per_object:
                continue
            image = cv2.imdecode(np.frombuffer(row["image"]["bytes"], np.uint8),
                                 cv2.IMREAD_GRAYSCALE)
            b = row["box"]
            x1, y1 = int(np.floor(b["x1"])), int(np.floor(b["y1"]))
            x2, y2 = int(np.ceil(b["x2"])), int(np.ceil(b["y2"]))
            crop = image[max(0, y1):y2, max(0, x1):x2]
            if crop.size == 0:
                continue
            points, descriptors = self._features(crop)
            if descriptors is not None and len(points) >= self.min_inliers:
                crops.append(Exemplar(points, descriptors, crop.shape[1], crop.shape[0]))
        if not any(found.values()):
            raise DetectorError(f"{path} has no accepted or corrected boxes with enough "
                                "texture to use as exemplars")
        return found

    def detect(self, requests: Sequence[DetectionRequest]) -> list[Detections]:
        return [self._one(r) for r in requests]

    def _one(self, request: DetectionRequest) -> Detections:
        import cv2

        gray = cv2.cvtColor(request.image, cv2.COLOR_RGB2GRAY)
        scale = min(1.0, self.max_side / max(gray.shape))
        if scale < 1:
            gray = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        points, descriptors = self._features(gray)
        boxes, scores, ids, flags = [], [], [], []
        for q, query in enumerate(request.queries):
            crops = self.exemplars.get(query, [])
            if not crops:
                flags.append("no_exemplar")
                continue
            for crop in crops:
                match = self._match(crop, points, descriptors)
                if match is not None:
                    box, inliers = match
                    boxes.append(box / scale)
                    scores.append(inliers / (inliers + 20.0))
                    ids.append(q)
        if not boxes:
            flags.append("no_match")
            return Detections(np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64),
                              {"flags": sorted(set(flags))})
        return Detections(np.asarray(boxes), scores, ids, {"flags": sorted(set(flags))}).clipped(
            request.width, request.height).sorted()

    def _match(self, crop: Exemplar, points: np.ndarray, descriptors: np.ndarray | None):
        import cv2

        if descriptors is None or len(points) < self.min_inliers:
            return None
        norm = cv2.NORM_L2 if self.feature == "sift" else cv2.NORM_HAMMING
        pairs = cv2.BFMatcher(norm).knnMatch(crop.descriptors, descriptors, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < self.ratio * p[1].distance]
        if len(good) < self.min_inliers:
            return None
        source = crop.points[[m.queryIdx for m in good]]
        target = points[[m.trainIdx for m in good]]
        homography, inlier_mask = cv2.findHomography(source, target, cv2.RANSAC, 5.0)
        if homography is None or int(inlier_mask.sum()) < self.min_inliers:
            return None
        corners = np.array([[0, 0], [crop.width, 0], [crop.width, crop.height],
                            [0, crop.height]], dtype=np.float32).reshape(-1, 1, 2)
        quad = cv2.perspectiveTransform(corners, homography).reshape(-1, 2)
        if not cv2.isContourConvex(quad.astype(np.float32)):
            return None
        area = cv2.contourArea(quad.astype(np.float32))
        if not 0.05 < area / (crop.width * crop.height) < 20:
            return None
        box = np.array([quad[:, 0].min(), quad[:, 1].min(), quad[:, 0].max(), quad[:, 1].max()])
        return box, int(inlier_mask.sum())


def _has_sift() -> bool:
    import cv2

    return hasattr(cv2, "SIFT_create")
