"""Exemplar propagation: once a person accepted one box of an object, find it in its other photos.

Two ways to match, picked by whether a ``model`` is given:

- **Keypoints** (the default, no model): keypoints (SIFT; ORB where SIFT is unavailable) of each
  accepted crop are matched against the image with Lowe's ratio test, and a RANSAC homography
  maps the crop's corners into the image; the projected quadrilateral's bounds are the box and
  the inlier count gives the score. Works on textured objects seen from nearby viewpoints (the
  phone-photo case); a plain object gets no match, and says so in ``Detections.extra["flags"]``
  so its row goes to review.
- **OWL image-guided** (``model=`` an OWLv2 or OWL-ViT checkpoint): each accepted crop is a query
  image, as in transformers' ``image_guided_detection``: its embedding is the class embedding of
  the crop's most object-like box (OWLv2) or of its box closest to the whole crop (OWL-ViT), and
  every box of the image is scored against it. The checkpoint loads through the transformers
  backend (``TransformersDetector``: local files unless ``allow_download``, safetensors only,
  never remote code), so plain objects and other viewpoints match too.

The OWL mode composes the model's own steps (``image_embedder``, ``embed_image_query``,
``class_predictor``, ``box_predictor``) instead of calling ``image_guided_detection`` per pair,
and post-processes with the transformers backend's ``owl_to_detections`` instead of
``post_process_image_guided_detection``. Same logits and boxes (``tests/detect/test_exemplar.py``
checks it), but:

1. ``image_guided_detection`` takes one query image per target image, so K exemplars would encode
   each image K times; here the crops are embedded once, when the detector is made, and each
   image is encoded once and scored against every exemplar of its queries. An object's score for
   a box is its best exemplar's (the boxes depend on the image only, so the exemplars share them).
2. ``post_process_image_guided_detection`` returns display alphas, not scores: the best box of
   every image gets 1.0 whatever it looks like (annotate would auto-accept it), and an image with
   no positive score is left out of the list, shifting the rest of the batch. Here a score is
   the sigmoid of the box's logit, as in the text-query path.
3. OWLv2 pads each image at the bottom/right to a square, so its boxes scale by ``max(h, w)``
   and are then clipped to the real image (``owl_to_detections``' ``square_pad``).

Boxes then go through per-query non-maximum suppression (``nms_keep``), as transformers' image-
guided post-processing does, and each answers one of the request's queries (an object name).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ovla_data.detect.base import DetectionRequest, Detections, Detector, DetectorError

REVIEWED_STATUSES = ("accepted", "corrected")
BOXED_STATUSES = ("auto", "accepted", "corrected")
"""Statuses whose boxes can serve as exemplars (``statuses``: reviewed ones by default; add
``auto`` to also trust what the decision rules accepted, as ``add-object --yes`` does)."""
OWL_MODEL_TYPES = ("owlv2", "owlvit")
"""The config ``model_type`` values the image-guided mode runs."""


@dataclass(frozen=True)
class Exemplar:
    """One accepted crop's keypoints: points (N x 2, crop pixels), descriptors, crop size."""

    points: np.ndarray
    descriptors: np.ndarray
    width: int
    height: int


def nms_keep(xyxy: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Indices of the boxes greedy non-maximum suppression keeps, highest score first.

    A box is dropped when it overlaps a kept, higher-scoring box with IoU above
    ``iou_threshold``; at 1.0 or more nothing is dropped (transformers' convention).

    Examples:
        >>> nms_keep(np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 0, 30, 10]]),
        ...          np.array([0.5, 0.9, 0.4]), 0.3).tolist()
        [1, 2]
    """
    from ovla_data.boxes import box_iou

    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    if iou_threshold >= 1.0 or len(order) < 2:
        return order
    iou = box_iou(xyxy, xyxy)
    dropped = np.zeros(len(order), dtype=bool)
    kept = []
    for i in order:
        if dropped[i]:
            continue
        kept.append(i)
        dropped |= iou[i] > iou_threshold
    return np.asarray(kept, dtype=np.int64)


class ExemplarDetector(Detector):
    """Finds objects by matching the crops of their accepted boxes.

    ``exemplars`` is a reviewed (or annotated) shard set: rows whose status is accepted or
    corrected give their object's crops, at most ``per_object`` each.

    Keypoint mode (no ``model``): ``min_inliers`` is the fewest RANSAC inliers that count as a
    match, ``ratio`` is Lowe's ratio, ``feature`` sift or orb, ``max_side`` the longest image side
    matched (larger images are shrunk first).

    OWL image-guided mode: ``model`` is an OWLv2 or OWL-ViT checkpoint (a local directory, or a
    Hub id with ``allow_download``), with ``device``, ``allow_download`` and ``revision`` as for
    the transformers detector; a box is kept when its score is above ``threshold``, overlapping
    boxes of one query go through NMS at ``nms_threshold``, and ``batch_size`` images (or crops)
    go through the model at once. ``model_id`` and ``revision`` are then the checkpoint's, and
    ``settings()`` carries a digest of the crops used.
    """

    name = "exemplar"

    def __init__(self, *, exemplars: str | Path | None = None, per_object: int = 5,
                 min_inliers: int = 10, ratio: float = 0.75, feature: str = "sift",
                 max_side: int = 1024, model: str | Path | None = None, threshold: float = 0.1,
                 nms_threshold: float = 0.3, batch_size: int = 8, device: str = "auto",
                 allow_download: bool = False, revision: str | None = None,
                 statuses: str | Sequence[str] = REVIEWED_STATUSES, **_: Any) -> None:
        if exemplars is None:
            raise DetectorError("the exemplar detector needs a reviewed shard set with "
                                "accepted boxes (exemplars=PATH)")
        if isinstance(statuses, str):
            statuses = [s.strip() for s in statuses.split(",") if s.strip()]
        self.statuses = tuple(sorted(set(statuses)))
        if not self.statuses or not set(self.statuses) <= set(BOXED_STATUSES):
            raise DetectorError(f"exemplar statuses must be some of {', '.join(BOXED_STATUSES)}, "
                                f"got {list(statuses)}")
        if not (isinstance(per_object, int) and per_object >= 1):
            raise DetectorError(f"per_object must be a positive integer, got {per_object!r}")
        self.per_object = per_object
        self._owl: Any = None
        if model is not None and str(model).strip():
            self._init_owl(Path(exemplars), str(model), threshold=threshold,
                           nms_threshold=nms_threshold, batch_size=batch_size, device=device,
                           allow_download=allow_download, revision=revision)
            return
        self.mode = "keypoints"
        if feature not in ("sift", "orb"):
            raise DetectorError(f"exemplar feature must be sift or orb, got {feature!r}")
        self.min_inliers, self.ratio = min_inliers, ratio
        self.max_side = max_side
        self.feature = feature if feature == "orb" or _has_sift() else "orb"
        self.model_id = str(exemplars)
        self.exemplars = self._load(Path(exemplars))
        self.revision = self.exemplar_digest

    def settings(self) -> dict[str, Any]:
        if self.mode == "owl":
            return {"mode": self.mode, "model_type": self.model_type,
                    "threshold": self.threshold, "nms_threshold": self.nms_threshold,
                    "per_object": self.per_object, "objects": self.objects,
                    "exemplars": self.exemplar_digest, "statuses": list(self.statuses),
                    "dtype": self.dtype}
        return {"feature": self.feature, "per_object": self.per_object,
                "min_inliers": self.min_inliers, "ratio": self.ratio,
                "objects": sorted(self.exemplars), "statuses": list(self.statuses)}

    def close(self) -> None:
        if self._owl is not None:
            self._owl.close()
            self._owl = None
            self._queries = {}

    def detect(self, requests: Sequence[DetectionRequest]) -> list[Detections]:
        if self.mode == "owl":
            return self._detect_owl(list(requests))
        return [self._one(r) for r in requests]

    # -- exemplar crops -------------------------------------------------------------------------

    def _reviewed_rows(self, path: Path, wanted: Callable[[str], bool]
                       ) -> Iterator[tuple[str, dict[str, Any]]]:
        """(object, row with its image) of each row with a box whose status is one of
        ``statuses``, read only while ``wanted(object)`` (images are read row by row)."""
        from ovla_data.shards import ShardReader

        reader = ShardReader(path)
        if "status" not in reader.schema.names or reader.kind != "image":
            raise DetectorError(f"{path} is not a reviewed image shard set")
        picks = [(i, row["object"]) for i, row in enumerate(
                 reader.iter_rows(columns=["object", "box", "status"]))
                 if row["status"] in self.statuses and row["box"] is not None]
        for index, obj in picks:
            if wanted(obj):
                yield obj, reader.row(index, columns=["object", "image", "box", "status"])

    @staticmethod
    def _crop(row: dict[str, Any], flags: int) -> np.ndarray | None:
        """The row's box cut out of its image (decoded with cv2 ``flags``), or None if empty."""
        import cv2

        image = cv2.imdecode(np.frombuffer(row["image"]["bytes"], np.uint8), flags)
        if image is None:
            return None
        b = row["box"]
        x1, y1 = int(np.floor(b["x1"])), int(np.floor(b["y1"]))
        x2, y2 = int(np.ceil(b["x2"])), int(np.ceil(b["y2"]))
        crop = image[max(0, y1):y2, max(0, x1):x2]
        return crop if crop.size else None

    # -- keypoint mode --------------------------------------------------------------------------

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

        found: dict[str, list[Exemplar]] = {}
        digest = hashlib.sha256()
        for obj, row in self._reviewed_rows(
                path, lambda o: len(found.get(o, [])) < self.per_object):
            crops = found.setdefault(obj, [])
            crop = self._crop(row, cv2.IMREAD_GRAYSCALE)
            if crop is None:
                continue
            digest.update(json.dumps([obj, crop.shape]).encode())
            digest.update(crop.tobytes())
            points, descriptors = self._features(crop)
            if descriptors is not None and len(points) >= self.min_inliers:
                crops.append(Exemplar(points, descriptors, crop.shape[1], crop.shape[0]))
        if not any(found.values()):
            raise DetectorError(f"{path} has no {' or '.join(self.statuses)} boxes with enough "
                                "texture to use as exemplars")
        self.exemplar_digest = "sha256:" + digest.hexdigest()
        return found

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

    # -- OWL image-guided mode ------------------------------------------------------------------

    def _init_owl(self, exemplars: Path, model: str, *, threshold: float, nms_threshold: float,
                  batch_size: int, device: str, allow_download: bool,
                  revision: str | None) -> None:
        from ovla_data.detect.hf import TransformersDetector

        for label, value in (("threshold", threshold), ("nms_threshold", nms_threshold)):
            if not (isinstance(value, int | float) and 0.0 <= value <= 1.0):
                raise DetectorError(f"{label} must be a number in [0, 1], got {value!r}")
        if not (isinstance(batch_size, int) and batch_size >= 1):
            raise DetectorError(f"batch_size must be a positive integer, got {batch_size!r}")
        self.mode = "owl"
        self.threshold, self.nms_threshold = float(threshold), float(nms_threshold)
        self.batch_size = batch_size
        # a local checkpoint of another kind is refused before its weights are loaded
        local = TransformersDetector._local_directory(model)
        if local is not None:
            try:
                model_type = json.loads((local / "config.json").read_text()).get("model_type")
            except (OSError, ValueError, AttributeError):
                model_type = None  # TransformersDetector says what is wrong with the config
            if model_type is not None:
                self._check_owl(model, model_type)
        self._owl = TransformersDetector(model, threshold=self.threshold, batch_size=batch_size,
                                         device=device, allow_download=allow_download,
                                         revision=revision)
        self._check_owl(model, self._owl.model_type)
        self.model_type: str = self._owl.model_type
        self.model_id, self.revision = self._owl.model_id, self._owl.revision
        self.dtype = str(self._owl.dtype).removeprefix("torch.")
        self._queries: dict[str, Any] = self._embed_exemplars(exemplars)
        self.objects = sorted(self._queries)

    @staticmethod
    def _check_owl(model: str, model_type: str) -> None:
        if model_type not in OWL_MODEL_TYPES:
            raise DetectorError(
                f"model {model!r} is a {model_type!r} model; the exemplar detector's image-"
                f"guided mode needs an OWLv2 or OWL-ViT checkpoint ({', '.join(OWL_MODEL_TYPES)})")

    def _pixels(self, images: Sequence[np.ndarray]) -> Any:
        return self._owl.pixel_values(images).to(self._owl.device, self._owl.dtype)

    def _image_features(self, pixels: Any) -> tuple[Any, Any]:
        """(patch features B x P x D, feature map B x h x w x D) of preprocessed images."""
        feature_map = self._owl._model.image_embedder(pixel_values=pixels)[0]
        b, h, w, d = feature_map.shape
        return feature_map.reshape(b, h * w, d), feature_map

    def _embed_exemplars(self, path: Path) -> dict[str, Any]:
        """Object name -> its crops' query embeddings (K x D), from ``embed_image_query``."""
        import cv2

        crops: dict[str, list[np.ndarray]] = {}
        for obj, row in self._reviewed_rows(
                path, lambda o: len(crops.get(o, [])) < self.per_object):
            crops.setdefault(obj, [])
            crop = self._crop(row, cv2.IMREAD_COLOR)
            if crop is not None:
                crops[obj].append(np.ascontiguousarray(crop[:, :, ::-1]))
        crops = {obj: found for obj, found in crops.items() if found}
        if not crops:
            raise DetectorError(f"{path} has no {' or '.join(self.statuses)} boxes to use as "
                                "exemplars")
        digest = hashlib.sha256()
        for obj in sorted(crops):
            for crop in crops[obj]:
                digest.update(json.dumps([obj, crop.shape]).encode())
                digest.update(crop.tobytes())
        self.exemplar_digest = "sha256:" + digest.hexdigest()

        torch = self._owl._torch
        flat = [(obj, crop) for obj in sorted(crops) for crop in crops[obj]]
        embeds = []
        with torch.inference_mode():
            for start in range(0, len(flat), self.batch_size):
                batch = [crop for _, crop in flat[start:start + self.batch_size]]
                feats, feature_map = self._image_features(self._pixels(batch))
                query, _, _ = self._owl._model.embed_image_query(feats, feature_map)
                if query is None or query.shape[0] != len(batch):
                    names = sorted({obj for obj, _ in flat[start:start + self.batch_size]})
                    raise DetectorError(f"model {self.model_id!r} found no query box in an "
                                        f"exemplar crop of {', '.join(names)} in {path}")
                embeds.append(query[:, 0])
        embeds_all = torch.cat(embeds)
        out, start = {}, 0
        for obj in sorted(crops):
            out[obj] = embeds_all[start:start + len(crops[obj])]
            start += len(crops[obj])
        return out

    def _detect_owl(self, requests: list[DetectionRequest]) -> list[Detections]:
        if self._owl is None:
            raise DetectorError("this exemplar detector is closed")
        results: list[Detections | None] = [None] * len(requests)
        todo = []
        for i, request in enumerate(requests):
            if any(q in self._queries for q in request.queries):
                todo.append(i)
            else:
                results[i] = Detections(np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64),
                                        {"flags": ["no_exemplar", "no_match"]})
        for start in range(0, len(todo), self.batch_size):
            batch = todo[start:start + self.batch_size]
            for i, found in zip(batch, self._owl_batch([requests[i] for i in batch]),
                                strict=True):
                results[i] = found
        return results  # type: ignore[return-value]

    def _owl_batch(self, batch: list[DetectionRequest]) -> list[Detections]:
        """One forward pass: each image against every exemplar of the batch's objects."""
        from ovla_data.detect.hf import owl_to_detections

        torch = self._owl._torch
        columns: dict[str, slice] = {}
        used = 0
        for request in batch:
            for query in request.queries:
                if query in self._queries and query not in columns:
                    columns[query] = slice(used, used + len(self._queries[query]))
                    used = columns[query].stop
        query_embeds = torch.cat([self._queries[q] for q in columns])
        with torch.inference_mode():
            feats, feature_map = self._image_features(self._pixels([r.image for r in batch]))
            logits, _ = self._owl._model.class_predictor(
                feats, query_embeds[None].expand(len(batch), -1, -1))
            boxes = self._owl._model.box_predictor(feats, feature_map)
        logits = logits.float().cpu().numpy()
        boxes = boxes.float().cpu().numpy()
        out = []
        for i, request in enumerate(batch):
            # one column per query of this request: its best exemplar's logit for each box
            per_query = np.full((logits.shape[1], len(request.queries)), -np.inf)
            flags = []
            for q, query in enumerate(request.queries):
                if query in columns:
                    per_query[:, q] = logits[i][:, columns[query]].max(axis=1)
                else:
                    flags.append("no_exemplar")
            found = owl_to_detections(per_query, boxes[i], len(request.queries), request.width,
                                      request.height, square_pad=self.model_type == "owlv2",
                                      threshold=self.threshold)
            keep = []
            for q in range(len(request.queries)):
                mine = np.flatnonzero(found.query_ids == q)
                keep.extend(mine[nms_keep(found.xyxy[mine], found.scores[mine],
                                          self.nms_threshold)])
            if not keep:
                flags.append("no_match")
            out.append(Detections(found.xyxy[keep], found.scores[keep], found.query_ids[keep],
                                  {"flags": sorted(set(flags))}).sorted())
        return out


def _has_sift() -> bool:
    import cv2

    return hasattr(cv2, "SIFT_create")
