"""The one contract every detector backend implements.

``Detector.detect(requests) -> list[Detections]``: one request per image (an RGB uint8 array
and the queries to look for), one ``Detections`` per request, in order. Boxes are absolute
float pixel xyxy on that image, clipped to it; each box has a score in [0, 1] and the index of
the query it answers (never a raw token phrase). Backends import their heavy dependencies
lazily and name the extra to install when one is missing.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ovla_data.errors import OvlaError


class DetectorError(OvlaError):
    """A detector that cannot be made or cannot answer (bad model, API failure, bad output)."""


@dataclass(frozen=True)
class DetectionRequest:
    """One image (H x W x 3 uint8 RGB) and the object names to find in it.

    ``meta`` carries what the row knows besides pixels (``sample_id``, sim ``truth``), for the
    backends that use it (``fixed``, ``sim-gt``); model backends ignore it.
    """

    image: np.ndarray
    queries: tuple[str, ...]
    meta: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        image = self.image
        if not (isinstance(image, np.ndarray) and image.ndim == 3 and image.shape[2] == 3
                and image.dtype == np.uint8 and image.shape[0] > 0 and image.shape[1] > 0):
            shape = getattr(image, "shape", None)
            dtype = getattr(image, "dtype", None)
            raise DetectorError(f"a request needs an H x W x 3 uint8 RGB image, got shape "
                                f"{shape} dtype {dtype}")
        queries = tuple(self.queries)
        if not queries or not all(isinstance(q, str) and q.strip() for q in queries):
            raise DetectorError(f"a request needs one or more non-empty queries, got {queries!r}")
        object.__setattr__(self, "queries", queries)

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


@dataclass(frozen=True)
class Detections:
    """A detector's answer for one image, struct-of-arrays (like supervision's Detections).

    ``xyxy`` (N, 4) float64 pixels on the image, ``scores`` (N,) in [0, 1], ``query_ids`` (N,)
    int64 indices into the request's queries. Validated where made: the message names the bad
    value.
    """

    xyxy: np.ndarray
    scores: np.ndarray
    query_ids: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        xyxy = np.asarray(self.xyxy, dtype=np.float64).reshape(-1, 4)
        scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        query_ids = np.asarray(self.query_ids, dtype=np.int64).reshape(-1)
        if not len(xyxy) == len(scores) == len(query_ids):
            raise DetectorError(f"detections need as many boxes, scores and query ids: "
                                f"{len(xyxy)}, {len(scores)}, {len(query_ids)}")
        if not np.isfinite(xyxy).all():
            first = xyxy[~np.isfinite(xyxy).all(axis=1)][0].tolist()
            raise DetectorError(f"detection boxes must be finite, got {first}")
        bad = (scores < 0) | (scores > 1) | ~np.isfinite(scores)
        if bad.any():
            raise DetectorError(f"detection scores must be in [0, 1], got {scores[bad][0]}")
        if (query_ids < 0).any():
            raise DetectorError(f"query ids must be >= 0, got {query_ids[query_ids < 0][0]}")
        object.__setattr__(self, "xyxy", xyxy)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "query_ids", query_ids)

    @classmethod
    def empty(cls) -> Detections:
        return cls(np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.scores)

    def sorted(self) -> Detections:
        """Highest score first (stable, so ties keep the backend's order)."""
        order = np.argsort(-self.scores, kind="stable")
        return Detections(self.xyxy[order], self.scores[order], self.query_ids[order],
                          self.extra)

    def for_query(self, query_id: int) -> Detections:
        keep = self.query_ids == query_id
        return Detections(self.xyxy[keep], self.scores[keep], self.query_ids[keep], self.extra)

    def clipped(self, width: int, height: int) -> Detections:
        """Boxes clipped to the image; boxes left with no area are dropped."""
        from ovla_data.boxes import clip_xyxy

        xyxy = clip_xyxy(self.xyxy, width, height).reshape(-1, 4)
        keep = (xyxy[:, 2] > xyxy[:, 0]) & (xyxy[:, 3] > xyxy[:, 1])
        return Detections(xyxy[keep], self.scores[keep], self.query_ids[keep], self.extra)


class Detector(ABC):
    """Base class of backends: subclasses set ``name`` and implement ``detect``.

    ``model_id`` and ``revision`` say which weights answered (for provenance and the result
    cache); ``settings()`` returns the options that change answers (thresholds, sizes).
    """

    name: str = "detector"
    model_id: str | None = None
    revision: str | None = None

    @abstractmethod
    def detect(self, requests: Sequence[DetectionRequest]) -> list[Detections]:
        """One ``Detections`` per request, in order, boxes clipped to each image."""

    def settings(self) -> dict[str, Any]:
        return {}

    def close(self) -> None:  # noqa: B027 - most backends hold nothing to release
        """Release models, sessions or servers (idempotent)."""

    def __enter__(self) -> Detector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
