"""DINO-X through DeepDataSpace's V2 REST API (the detector the ObjectVLA paper used).

One task per image, standard library HTTP only (the vendor SDK is not used: importing it starts an
error-reporting service tagged with the API token):

1. ``POST {endpoint}/v2/task/dinox/detection`` with headers ``Token``, ``Content-Type:
   application/json`` and an ``Idempotency-Key`` that stays the same across retries of that POST,
   and the JSON body::

       {"model": "DINO-X-1.0", "image": "data:image/jpeg;base64,...",
        "prompt": {"type": "text", "text": "red cup.can"}, "targets": ["bbox"],
        "bbox_threshold": 0.25, "iou_threshold": 0.8}

   answered by ``{"code": 0, "msg": "...", "data": {"task_uuid": "..."}}``.
2. ``GET {endpoint}/v2/task_status/{task_uuid}`` until ``data.status`` is ``success`` (boxes in
   ``data.result.objects``: ``bbox`` [x1, y1, x2, y2] pixels of the sent image, ``score``,
   ``category`` = the prompt word) or ``failed`` (``data.error``); ``waiting`` and ``running`` are
   polled every ``poll_interval_s`` until ``max_wait_s``.

This is the format of IDEA-Research's ``dds-cloudapi-sdk`` (``tasks/v2_task.py``,
``tasks/base.py``, ``config.py``) and its DINO-X demos.

Retries (``max_retries``, exponential backoff ``backoff_s * 2**attempt`` capped at 30 s, no jitter;
a numeric ``Retry-After`` header is honoured, capped at 60 s): HTTP 429 and 5xx, a JSON ``code``
in ``RETRY_JSON_CODES``, time-outs and connection errors. Any other HTTP 4xx (401 bad token, 400)
or non-zero JSON ``code`` fails at once with the status and the server's message; so does a
redirect (it would carry the token elsewhere). The API token never appears in a message, ``repr``
or ``settings()``.
"""

from __future__ import annotations

import http.client
import json
import logging
import os
import time
import urllib.error
import urllib.request
import uuid
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ovla_data.detect.base import DetectionRequest, Detections, Detector, DetectorError

__all__ = ["DEFAULT_ENDPOINT", "ENDPOINT_ENV", "RETRY_JSON_CODES", "TOKEN_ENV", "DinoXDetector"]

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "https://api.deepdataspace.com"
TOKEN_ENV = "DDS_CLOUDAPI_TOKEN"
ENDPOINT_ENV = "DDS_CLOUDAPI_ENDPOINT"
DETECTION_PATH = "/v2/task/dinox/detection"
STATUS_PATH = "/v2/task_status/"
MODEL = "DINO-X-1.0"
JPEG_QUALITY = 95
RETRY_JSON_CODES = frozenset({429})
"""JSON ``code`` values retried like HTTP 429. The public SDK documents only ``code == 0`` for
success (anything else raises with ``msg``); no rate-limit code is published, so a body that
mirrors HTTP 429 is the one retried. HTTP 429/5xx statuses are always retried."""
_MAX_BACKOFF_S = 30.0
_MAX_RETRY_AFTER_S = 60.0
_MESSAGE_CHARS = 200


class _Retryable(Exception):
    """A failure worth another try (rate limit, server error, time-out, dropped connection)."""

    def __init__(self, message: str, retry_after: float | None = None) -> None:
        super().__init__(message)
        self.retry_after = retry_after


def _normalise(text: str) -> str:
    """How a query and a returned category are compared: lower case, '.' as space, one space."""
    return " ".join(text.replace(".", " ").lower().split())


def _endpoint_url(raw: str) -> str:
    endpoint = raw.strip().rstrip("/")
    if "://" not in endpoint:  # the SDK's DDS_CLOUDAPI_ENDPOINT is a bare host name
        endpoint = f"https://{endpoint}"
    scheme, _, rest = endpoint.partition("://")
    if scheme not in ("http", "https") or not rest:
        raise DetectorError(f"the DINO-X endpoint must be an http(s) URL or a host name, "
                            f"got {raw!r}")
    return endpoint


def _retry_after(headers: Any) -> float | None:
    value = headers.get("Retry-After") if headers is not None else None
    try:
        seconds = float(value)
    except (TypeError, ValueError):
        return None
    return min(max(seconds, 0.0), _MAX_RETRY_AFTER_S)


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    """Redirects are refused (urllib would forward the ``Token`` header to the new host)."""

    def redirect_request(self, req, fp, code, msg, headers, newurl):
        return None


class DinoXDetector(Detector):
    """DINO-X over DeepDataSpace's cloud API; one task per image, polled until done.

    Options: ``token`` (default: ``$DDS_CLOUDAPI_TOKEN``), ``endpoint`` (default:
    ``$DDS_CLOUDAPI_ENDPOINT`` or ``https://api.deepdataspace.com``), ``threshold`` (the API's
    ``bbox_threshold``), ``iou_threshold``, ``timeout_s`` (per HTTP call), ``poll_interval_s``,
    ``max_wait_s`` (per image, from the first POST), ``max_retries``, ``backoff_s``, ``max_side``
    (longest side of the image sent; boxes come back on the original image) and ``sleep`` (a
    ``time.sleep`` stand-in for tests; the time it is asked to sleep counts towards
    ``max_wait_s``).
    """

    name = "dinox"

    def __init__(
        self,
        *,
        token: str | None = None,
        endpoint: str | None = None,
        model: str = MODEL,
        threshold: float = 0.25,
        iou_threshold: float = 0.8,
        timeout_s: float = 30.0,
        poll_interval_s: float = 1.0,
        max_wait_s: float = 120.0,
        max_retries: int = 4,
        backoff_s: float = 1.0,
        max_side: int = 1536,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        token = (token if token is not None else os.environ.get(TOKEN_ENV, "")).strip()
        if not token:
            raise DetectorError(f"the dinox detector needs a DINO-X API token: set {TOKEN_ENV} "
                                f"(or pass token=...); request one at deepdataspace.com")
        if not all(33 <= ord(c) <= 126 for c in token):
            # http.client would echo a bad header value (the token) in its own error.
            raise DetectorError(f"the DINO-X API token (from token= or {TOKEN_ENV}) has "
                                f"spaces or non-ASCII characters; copy it again")
        for label, value in (("threshold", threshold), ("iou_threshold", iou_threshold)):
            if not 0.0 <= float(value) <= 1.0:
                raise DetectorError(f"dinox {label} must be in [0, 1], got {value!r}")
        for label, value in (("timeout_s", timeout_s), ("max_wait_s", max_wait_s)):
            if not float(value) > 0:
                raise DetectorError(f"dinox {label} must be > 0, got {value!r}")
        for label, value in (("poll_interval_s", poll_interval_s), ("backoff_s", backoff_s)):
            if not float(value) >= 0:
                raise DetectorError(f"dinox {label} must be >= 0, got {value!r}")
        if int(max_retries) != max_retries or max_retries < 0:
            raise DetectorError(f"dinox max_retries must be an integer >= 0, got {max_retries!r}")
        if int(max_side) != max_side or max_side < 32:
            raise DetectorError(f"dinox max_side must be an integer >= 32, got {max_side!r}")
        if not isinstance(model, str) or not model.strip():
            raise DetectorError(f"dinox model must be a model name, got {model!r}")

        self._token = token
        self.endpoint = _endpoint_url(endpoint if endpoint is not None
                                      else os.environ.get(ENDPOINT_ENV) or DEFAULT_ENDPOINT)
        self.model_id = model.strip()
        self.revision = None
        self.threshold = float(threshold)
        self.iou_threshold = float(iou_threshold)
        self.timeout_s = float(timeout_s)
        self.poll_interval_s = float(poll_interval_s)
        self.max_wait_s = float(max_wait_s)
        self.max_retries = int(max_retries)
        self.backoff_s = float(backoff_s)
        self.max_side = int(max_side)
        self._sleep = sleep
        self._slept = 0.0
        self._opener = urllib.request.build_opener(_NoRedirect)

    def __repr__(self) -> str:
        return (f"DinoXDetector(endpoint={self.endpoint!r}, model={self.model_id!r}, "
                f"threshold={self.threshold}, iou_threshold={self.iou_threshold}, "
                f"max_side={self.max_side})")

    def settings(self) -> dict[str, Any]:
        return {"threshold": self.threshold, "iou_threshold": self.iou_threshold,
                "max_side": self.max_side}

    # -- the contract ------------------------------------------------------------------------

    def detect(self, requests: Sequence[DetectionRequest]) -> list[Detections]:
        return [self._detect_one(request) for request in requests]

    def _detect_one(self, request: DetectionRequest) -> Detections:
        started = self._now()
        image_url, sent_w, sent_h = self._encode(request.image)
        prompt, lookup = self._prompt(request.queries)
        body = {"model": self.model_id, "image": image_url,
                "prompt": {"type": "text", "text": prompt}, "targets": ["bbox"],
                "bbox_threshold": self.threshold, "iou_threshold": self.iou_threshold}
        headers = {"Idempotency-Key": uuid.uuid4().hex}
        data = self._call("POST", DETECTION_PATH, body, headers)
        task_uuid = data.get("task_uuid")
        if not isinstance(task_uuid, str) or not task_uuid.strip():
            raise DetectorError(f"DINO-X answered POST {DETECTION_PATH} without data.task_uuid "
                                f"(keys: {sorted(data)})")
        result = self._wait(task_uuid, started)
        scale_x, scale_y = request.width / sent_w, request.height / sent_h
        return self._parse(result, lookup, scale_x, scale_y, task_uuid).clipped(
            request.width, request.height).sorted()

    # -- request building --------------------------------------------------------------------

    def _encode(self, image: np.ndarray) -> tuple[str, int, int]:
        """The image as a JPEG data URL, longest side at most ``max_side``; and its size."""
        import base64

        import cv2

        height, width = image.shape[:2]
        scale = min(1.0, self.max_side / max(height, width))
        bgr = np.ascontiguousarray(image[:, :, ::-1])
        if scale < 1.0:
            size = (max(1, min(self.max_side, round(width * scale))),
                    max(1, min(self.max_side, round(height * scale))))
            bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)
        ok, buffer = cv2.imencode(".jpg", bgr, [int(cv2.IMWRITE_JPEG_QUALITY), JPEG_QUALITY])
        if not ok:
            raise DetectorError(f"could not JPEG-encode a {width}x{height} image for DINO-X")
        encoded = base64.b64encode(buffer.tobytes()).decode("ascii")
        return f"data:image/jpeg;base64,{encoded}", int(bgr.shape[1]), int(bgr.shape[0])

    @staticmethod
    def _prompt(queries: Sequence[str]) -> tuple[str, dict[str, int]]:
        """``"red cup.can"`` and normalised word -> first query index ('.' is the separator, so
        a '.' inside a query is sent as a space)."""
        lookup: dict[str, int] = {}
        words = []
        for index, query in enumerate(queries):
            word = _normalise(query)
            if word and word not in lookup:
                lookup[word] = index
                words.append(" ".join(query.replace(".", " ").split()))
        if not words:
            raise DetectorError(f"dinox needs queries with letters or digits, got {queries!r}")
        return ".".join(words), lookup

    # -- polling -----------------------------------------------------------------------------

    def _wait(self, task_uuid: str, started: tuple[float, float]) -> dict[str, Any]:
        path = f"{STATUS_PATH}{task_uuid}"
        polls = 0
        while True:
            data = self._call("GET", path)
            polls += 1
            status = data.get("status")
            if status == "success":
                result = data.get("result")
                if not isinstance(result, dict) or not isinstance(result.get("objects"), list):
                    raise DetectorError(f"DINO-X task {task_uuid} succeeded without "
                                        f"data.result.objects")
                return result
            if status == "failed":
                error = self._clean(str(data.get("error") or data.get("msg") or "no message"))
                raise DetectorError(f"DINO-X task {task_uuid} failed: {error}")
            if status not in ("waiting", "running", "triggering"):
                raise DetectorError(f"DINO-X task {task_uuid} has unknown status "
                                    f"{self._clean(repr(status))}")
            waited = self._elapsed(started)
            if waited + self.poll_interval_s > self.max_wait_s:
                raise DetectorError(f"DINO-X task {task_uuid} still {status} after "
                                    f"{waited:.1f} s and {polls} polls (max_wait_s="
                                    f"{self.max_wait_s:g}); raise max_wait_s or retry later")
            self._pause(self.poll_interval_s)

    # -- parsing -----------------------------------------------------------------------------

    def _parse(self, result: dict[str, Any], lookup: dict[str, int], scale_x: float,
               scale_y: float, task_uuid: str) -> Detections:
        boxes, scores, query_ids = [], [], []
        unmapped = 0
        for index, item in enumerate(result["objects"]):
            try:
                category = item["category"]
                bbox = [float(v) for v in item["bbox"]]
                score = float(item["score"])
                if len(bbox) != 4 or not isinstance(category, str):
                    raise ValueError
            except (KeyError, TypeError, ValueError):
                raise DetectorError(f"DINO-X task {task_uuid} returned a malformed object "
                                    f"#{index}: {self._clean(repr(item))}") from None
            query_id = lookup.get(_normalise(category))
            if query_id is None:
                unmapped += 1
                continue
            boxes.append([bbox[0] * scale_x, bbox[1] * scale_y,
                          bbox[2] * scale_x, bbox[3] * scale_y])
            scores.append(min(max(score, 0.0), 1.0))
            query_ids.append(query_id)
        if not boxes:
            empty = Detections.empty()
            return Detections(empty.xyxy, empty.scores, empty.query_ids,
                              {"unmapped": unmapped, "task_uuid": task_uuid})
        return Detections(np.array(boxes), np.array(scores), np.array(query_ids),
                          {"unmapped": unmapped, "task_uuid": task_uuid})

    # -- HTTP with retries -------------------------------------------------------------------

    def _call(self, method: str, path: str, body: dict[str, Any] | None = None,
              extra_headers: dict[str, str] | None = None) -> dict[str, Any]:
        """The ``data`` object of a ``code == 0`` answer, retrying what is worth retrying."""
        attempts = self.max_retries + 1
        for attempt in range(attempts):
            try:
                return self._request(method, path, body, extra_headers)
            except _Retryable as err:
                if attempt + 1 >= attempts:
                    raise DetectorError(f"DINO-X {method} {path} failed after {attempts} "
                                        f"attempts: {err}; check the service or raise "
                                        f"max_retries") from None
                delay = min(self.backoff_s * 2 ** attempt, _MAX_BACKOFF_S)
                if err.retry_after is not None:
                    delay = max(delay, err.retry_after)
                log.debug("DINO-X %s %s: %s; retry %d/%d in %.1f s", method, path, err,
                          attempt + 1, self.max_retries, delay)
                self._pause(delay)
        raise AssertionError("unreachable")  # pragma: no cover

    def _request(self, method: str, path: str, body: dict[str, Any] | None,
                 extra_headers: dict[str, str] | None) -> dict[str, Any]:
        headers = {"Token": self._token, "Accept": "application/json"}
        data = None
        if body is not None:
            data = json.dumps(body).encode("utf-8")
            headers["Content-Type"] = "application/json"
        headers.update(extra_headers or {})
        req = urllib.request.Request(self.endpoint + path, data=data, headers=headers,
                                     method=method)
        try:
            with self._opener.open(req, timeout=self.timeout_s) as response:
                status, raw = response.status, response.read()
        except urllib.error.HTTPError as err:
            try:
                detail = self._server_message(err.read())
            except (OSError, http.client.HTTPException):
                detail = ""
            finally:
                err.close()
            message = f"HTTP {err.code} {self._clean(err.reason or '')}".rstrip()
            if detail:
                message += f": {detail}"
            if err.code == 429 or 500 <= err.code <= 599:
                raise _Retryable(message, _retry_after(err.headers)) from None
            hint = f" (check {TOKEN_ENV})" if err.code in (401, 403) else ""
            raise DetectorError(f"DINO-X {method} {path} refused: {message}{hint}") from None
        except (urllib.error.URLError, TimeoutError, ConnectionError,
                http.client.HTTPException, OSError) as err:
            reason = getattr(err, "reason", None) or err
            kind = "timed out" if isinstance(reason, TimeoutError) else "connection error"
            raise _Retryable(f"{kind} ({self._clean(str(reason) or type(reason).__name__)})"
                             ) from None
        try:
            payload = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            raise DetectorError(f"DINO-X {method} {path} answered HTTP {status} with non-JSON "
                                f"{self._clean(repr(raw[:80]))}") from None
        if not isinstance(payload, dict):
            raise DetectorError(f"DINO-X {method} {path} answered a JSON "
                                f"{type(payload).__name__}, not an object")
        code = payload.get("code", 0)
        if code != 0:
            msg = self._clean(str(payload.get("msg") or payload.get("message") or "no message"))
            if code in RETRY_JSON_CODES:
                raise _Retryable(f"API code {code}: {msg}")
            raise DetectorError(f"DINO-X {method} {path} refused: API code {code}: {msg}")
        result = payload.get("data")
        if not isinstance(result, dict):
            raise DetectorError(f"DINO-X {method} {path} answered without a data object "
                                f"(keys: {sorted(payload)})")
        return result

    def _server_message(self, raw: bytes) -> str:
        text = raw.decode("utf-8", "replace")
        try:
            payload = json.loads(text)
        except ValueError:
            return self._clean(text)
        if isinstance(payload, dict):
            for key in ("msg", "message", "error", "detail"):
                if payload.get(key):
                    return self._clean(str(payload[key]))
        return self._clean(text)

    def _clean(self, text: str) -> str:
        """One line, short, with the token blanked out (servers may echo request headers)."""
        text = " ".join(text.replace(self._token, "***").split())
        if len(text) > _MESSAGE_CHARS:
            text = text[:_MESSAGE_CHARS - 3] + "..."
        return text

    # -- time --------------------------------------------------------------------------------

    def _now(self) -> tuple[float, float]:
        return time.monotonic(), self._slept

    def _elapsed(self, since: tuple[float, float]) -> float:
        """Seconds since ``since``: wall time, or the time ``sleep`` was asked for if that is
        more (so a no-op test sleep still ends the polling loop at ``max_wait_s``)."""
        return max(time.monotonic() - since[0], self._slept - since[1])

    def _pause(self, seconds: float) -> None:
        if seconds > 0:
            self._slept += seconds
            self._sleep(seconds)
