"""The ``transformers`` backend: OWLv2, OWL-ViT, Grounding DINO, MM-Grounding-DINO and LLMDet.

Checkpoints load through ``AutoProcessor`` / ``AutoModelForZeroShotObjectDetection`` from a local
directory or a Hugging Face Hub id, safetensors only, never with remote code, and from local files
only unless ``allow_download=True``. The architecture comes from the config's ``model_type``:
``owlv2``, ``owlvit``, ``grounding-dino`` or ``mm-grounding-dino`` (LLMDet checkpoints are
``mm-grounding-dino``). torch and transformers are imported when a detector is made, never when
this module is imported.

Three traps of these models, each handled here and tested in ``tests/detect/test_hf.py``:

1. OWL pads a batch's shorter query lists with blank queries, and a blank query can win a box.
   ``owl_to_detections`` drops the logits past each image's own query count before it picks a
   box's query, so a box is always answered by a real query.
2. OWL boxes come back relative to the model input and unclipped. OWLv2 pads each image at the
   bottom/right to a square before resizing, so its boxes are relative to that square: they are
   scaled by ``max(h, w)`` on both axes (OWL-ViT stretches the image, so by ``w`` and ``h``), then
   clipped to the real image.
3. Grounding DINO reads one lower-case prompt ``"a red cup. a can."`` and scores each box against
   every prompt token; transformers' ``post_process_grounded_object_detection`` (5.x) turns
   those scores into decoded token phrases (its ``labels`` and ``text_labels`` are both strings,
   e.g. ``"red cup can"`` or ``"a red cup. a can. [SEP]"``). We skip the strings: the prompt is
   built here with each query's character span, the tokenizer's offsets say which query owns
   each token, and a box's query is the one that owns its highest-scoring token (special tokens
   and separators own none). Repeated words (``"red cup"``, ``"blue cup"``) stay apart by
   position, and no raw phrase is ever returned.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import os
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from ovla_data.boxes import cxcywh_to_xyxy
from ovla_data.detect.base import DetectionRequest, Detections, Detector, DetectorError
from ovla_data.errors import MissingDependencyError

__all__ = [
    "ARCHITECTURES",
    "TransformersDetector",
    "grounding_prompt",
    "grounding_to_detections",
    "owl_to_detections",
]

ARCHITECTURES: dict[str, str] = {
    "owlv2": "owl",
    "owlvit": "owl",
    "grounding-dino": "grounding",
    "mm-grounding-dino": "grounding",  # also LLMDet: its checkpoints are MM-Grounding-DINO ones
}
"""The config ``model_type`` values this backend runs, and which code path each takes."""

_Prompt = tuple[int, int, str, list[tuple[int, int]]]
"""One Grounding DINO pass: request index, id of its first query, prompt, query spans."""

INSTALL_HINT = "pip install 'ovla-data[hf]'"
MIN_TRANSFORMERS = (5, 27)
FINGERPRINT_BYTES = 1 << 20
"""How much of the start and of the end of each safetensors file the local fingerprint reads."""


def _sigmoid(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        return 1.0 / (1.0 + np.exp(-x))


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0].strip()


# ---------------------------------------------------------------------------------------------
# Pure post-processing (numpy in, Detections out), unit-tested with hand-made model outputs
# ---------------------------------------------------------------------------------------------


def owl_to_detections(
    logits: np.ndarray,
    pred_boxes: np.ndarray,
    num_queries: int,
    width: int,
    height: int,
    *,
    square_pad: bool,
    threshold: float,
) -> Detections:
    """One image's OWL output to ``Detections`` in pixels on the ``width`` x ``height`` image.

    ``logits`` (P, Q) are per-box query logits, where the batch padded this image's query list
    to Q with blank queries; only the first ``num_queries`` columns are real (trap 1), so the
    rest are dropped before a box's best query is chosen. ``pred_boxes`` (P, 4) are normalised
    cx, cy, w, h relative to the model input: with ``square_pad`` (OWLv2) that input is the image
    padded at the bottom/right to a ``max(h, w)`` square, so both axes scale by ``max(h, w)``;
    without it (OWL-ViT) by ``width`` and ``height`` (trap 2). Boxes are then clipped to the
    image. A box is kept when its score (the sigmoid of its best real query's logit) is above
    ``threshold``; the result is sorted by score.
    """
    logits = np.asarray(logits, dtype=np.float64)[:, :num_queries]
    if logits.shape[1] == 0:
        return Detections.empty()
    query_ids = logits.argmax(axis=1)
    scores = _sigmoid(logits[np.arange(len(logits)), query_ids])
    keep = scores > threshold
    side = float(max(width, height))
    scale = np.array([side] * 4) if square_pad else np.array([width, height, width, height])
    xyxy = cxcywh_to_xyxy(np.asarray(pred_boxes, dtype=np.float64)[keep].reshape(-1, 4)) * scale
    return Detections(xyxy, scores[keep], query_ids[keep]).clipped(width, height).sorted()


def _mirror_lerp(n: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(first index, second index, weight) of linear zoom from ``n`` to ``m`` samples with
    pixel-edge alignment and mirrored borders, as ``scipy.ndimage.zoom(order=1,
    mode="mirror", grid_mode=True)`` samples."""
    c = (np.arange(m, dtype=np.float64) + 0.5) * (n / m) - 0.5
    if n > 1:
        period = 2 * (n - 1)
        c = np.abs(c) % period
        c = np.where(c > n - 1, period - c, c)
    else:
        c = np.zeros_like(c)
    first = np.clip(np.floor(c).astype(np.int64), 0, n - 1)
    return first, np.minimum(first + 1, n - 1), (c - first).astype(np.float32)


def _zoom_square(image: np.ndarray, side: int) -> np.ndarray:
    """A square H x H x 3 float32 image zoomed to ``side`` like scipy's mirrored linear zoom:
    OpenCV's linear resize, which clamps at the borders where scipy mirrors, so the few
    border rows and columns sampled from outside the image are redone (upscaling only)."""
    import cv2

    n = image.shape[0]
    out = cv2.resize(image, (side, side), interpolation=cv2.INTER_LINEAR)
    if side <= n:
        return out
    first, second, weight = _mirror_lerp(n, side)
    centre = (np.arange(side) + 0.5) * (n / side) - 0.5
    edge = np.where((centre < 0) | (centre > n - 1))[0]
    w = weight[:, None, None]
    by_rows = image[first] * (1 - w) + image[second] * w  # side x n x 3
    we = weight[edge][None, :, None]
    out[:, edge] = by_rows[:, first[edge]] * (1 - we) + by_rows[:, second[edge]] * we
    rows = by_rows[edge]
    out[edge] = rows[:, first] * (1 - w.transpose(1, 0, 2)) + rows[:, second] * \
        w.transpose(1, 0, 2)
    return out


def owlv2_pixel_values(images: Sequence[np.ndarray], image_processor: Any) -> np.ndarray | None:
    """OWLv2's preprocessing with OpenCV: B x 3 x S x S float32, or None to use the processor.

    Hugging Face's OWLv2 processor without torchvision rescales to 0-1, pads to a square with
    zeros at the bottom and right, Gaussian-filters with sigma ``(factor - 1) / 2`` (mirrored
    borders) and zooms linearly to ``S`` with scipy, then normalises: about 35 ms for a 640x480
    image, more than a tiny model's forward and a large share of a GPU's. The same steps in
    OpenCV (``BORDER_REFLECT_101`` is scipy's ``mirror``; ``_zoom_square``) give the same
    values to float rounding, several times faster. A setting this does not reproduce (another
    processor class, padding or resizing off, a non-square size) returns None.
    """
    import cv2

    p = image_processor
    size = getattr(p, "size", None)
    height = getattr(size, "height", None)
    if not (type(p).__name__ == "Owlv2ImageProcessorPil" and height
            and height == getattr(size, "width", None) and getattr(p, "do_resize", False)
            and getattr(p, "do_pad", False) and getattr(p, "do_rescale", False)
            and getattr(p, "do_normalize", False)):
        return None
    mean = np.asarray(p.image_mean, np.float32)
    std = np.asarray(p.image_std, np.float32)
    out = np.empty((len(images), 3, height, height), np.float32)
    for i, image in enumerate(images):
        h, w = image.shape[:2]
        side = max(h, w)
        square = np.zeros((side, side, 3), np.float32)
        square[:h, :w] = image.astype(np.float32) * np.float32(p.rescale_factor)
        factor = side / height
        if factor > 1:
            sigma = (factor - 1) / 2
            radius = int(4.0 * sigma + 0.5)  # scipy's truncate = 4
            square = cv2.GaussianBlur(square, (2 * radius + 1, 2 * radius + 1), sigmaX=sigma,
                                      sigmaY=sigma, borderType=cv2.BORDER_REFLECT_101)
        resized = np.clip(_zoom_square(square, height), square.min(), square.max())
        out[i] = ((resized - mean) / std).transpose(2, 0, 1)
    return out


def _grounding_name(query: str) -> str:
    text = " ".join(re.sub(r"[.?]", " ", query.lower()).split())
    if not text:
        raise DetectorError(f"query {query!r} has no words left for Grounding DINO once "
                            f"'.' and '?' (its phrase separators) are removed")
    return text


def grounding_prompt(queries: Sequence[str]) -> tuple[str, list[tuple[int, int]]]:
    """Grounding DINO's prompt for the queries and each query's character span in it.

    Queries are lower-cased, ``.`` and ``?`` (the model's phrase separators) become spaces,
    whitespace collapses, and each query ends with ``". "``: ``["A red cup", "can"]`` gives
    ``"a red cup. can."`` with spans ``[(0, 9), (11, 14)]``.

    Examples:
        >>> grounding_prompt(["A red cup", "a can"])
        ('a red cup. a can.', [(0, 9), (11, 16)])
    """
    parts: list[str] = []
    spans: list[tuple[int, int]] = []
    start = 0
    for query in queries:
        text = _grounding_name(query)
        spans.append((start, start + len(text)))
        parts.append(text + ".")
        start += len(text) + 2
    return " ".join(parts), spans


def token_queries(offsets: Sequence[tuple[int, int]],
                  spans: Sequence[tuple[int, int]]) -> np.ndarray:
    """The query that owns each token (by its character offsets in the prompt), or -1 for none.

    Special tokens have empty offsets and separators lie between spans, so they own no query.

    Examples:
        >>> token_queries([(0, 0), (0, 1), (2, 5), (5, 6), (7, 10), (10, 11), (0, 0)],
        ...               [(0, 5), (7, 10)]).tolist()
        [-1, 0, 0, -1, 1, -1, -1]
    """
    owner = np.full(len(offsets), -1, dtype=np.int64)
    for t, (s, e) in enumerate(offsets):
        if e <= s:
            continue
        for q, (qs, qe) in enumerate(spans):
            if qs <= s and e <= qe:
                owner[t] = q
                break
    return owner


def grounding_to_detections(
    probs: np.ndarray,
    pred_boxes: np.ndarray,
    token_query: np.ndarray,
    width: int,
    height: int,
    *,
    threshold: float,
    text_threshold: float,
) -> Detections:
    """One image's Grounding DINO output to ``Detections`` in pixels on the image (trap 3).

    ``probs`` (N, T) are each box's token probabilities (sigmoid of the logits; T may exceed the
    prompt, the extra columns are padding), ``pred_boxes`` (N, 4) normalised cx, cy, w, h of the
    image itself (the model masks the batch padding), ``token_query`` the owner of each prompt
    token from ``token_queries``. A box answers the query owning its highest-probability token,
    with that probability as its score; tokens that belong to no query (``[CLS]``, ``[SEP]``,
    ``.``, padding) are ignored. The box is kept when that score is above ``threshold`` and above
    ``text_threshold``: the text threshold is where Grounding DINO's phrase starts, so a box kept
    with a lower score would have an empty phrase and no query.
    """
    probs = np.asarray(probs, dtype=np.float64)
    owner = np.full(probs.shape[1], -1, dtype=np.int64)
    known = np.asarray(token_query, dtype=np.int64)[: probs.shape[1]]
    owner[: len(known)] = known
    if len(probs) == 0 or not (owner >= 0).any():
        return Detections.empty()
    masked = np.where(owner[None, :] >= 0, probs, -1.0)
    best = masked.argmax(axis=1)
    scores = masked[np.arange(len(masked)), best]
    keep = (scores > threshold) & (scores > text_threshold)
    scale = np.array([width, height, width, height], dtype=np.float64)
    xyxy = cxcywh_to_xyxy(np.asarray(pred_boxes, dtype=np.float64)[keep].reshape(-1, 4)) * scale
    return Detections(xyxy, scores[keep], owner[best[keep]]).clipped(width, height).sorted()


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------


def _require_hf() -> tuple[Any, Any]:
    """Import torch and transformers, or raise ``MissingDependencyError`` naming the extra."""
    missing = []
    for module in ("transformers", "PIL", "scipy"):
        try:
            importlib.import_module(module)
        except ImportError:
            missing.append({"PIL": "pillow"}.get(module, module))
    if missing:
        raise MissingDependencyError(
            f"the transformers detector needs {', '.join(missing)}; {INSTALL_HINT}"
        )
    version = importlib.metadata.version("transformers")
    parts = tuple(int(p) for p in re.findall(r"\d+", version)[:2])
    if parts < MIN_TRANSFORMERS:
        raise MissingDependencyError(
            f"the transformers detector needs transformers>="
            f"{'.'.join(map(str, MIN_TRANSFORMERS))}, found {version}; {INSTALL_HINT}"
        )
    import torch
    import transformers

    return torch, transformers


def _looks_like_path(model: str) -> bool:
    """A string that can only be a filesystem path (a Hub id is ``name`` or ``owner/name``)."""
    return (model.startswith(("/", ".", "~")) or "\\" in model or model.count("/") > 1
            or model.endswith("/"))


def _weights_fingerprint(directory: Path) -> str | None:
    """``sha256:<hex>`` over each safetensors file's name, size, first and last MiB.

    The revision of a local checkpoint that is not a Hub cache snapshot. Reading 2 MiB per file
    keeps it instant for GB-sized weights; the last MiB is there because the first one holds
    the header and the first tensors in name order, which fine-tunes with a frozen backbone share.
    """
    files = sorted(directory.glob("*.safetensors"))
    if not files:
        return None
    digest = hashlib.sha256()
    for path in files:
        size = path.stat().st_size
        digest.update(f"{path.name}\0{size}\0".encode())
        with path.open("rb") as handle:
            digest.update(handle.read(FINGERPRINT_BYTES))
            if size > FINGERPRINT_BYTES:
                handle.seek(max(FINGERPRINT_BYTES, size - FINGERPRINT_BYTES))
                digest.update(handle.read())
    return "sha256:" + digest.hexdigest()


@contextmanager
def _quiet_progress_bars(transformers: Any) -> Iterator[None]:
    """Hide transformers' own "Loading weights" bars while loading (the library never prints)."""
    logging = transformers.utils.logging
    was_enabled = logging.is_progress_bar_enabled()
    logging.disable_progress_bar()
    try:
        yield
    finally:
        if was_enabled:
            logging.enable_progress_bar()


class TransformersDetector(Detector):
    """Open-vocabulary detection with a transformers zero-shot object detection checkpoint.

    Options: ``model`` (a local directory or a Hub id), ``threshold`` (box score, kept when
    above it), ``text_threshold`` (Grounding DINO only, see ``grounding_to_detections``),
    ``batch_size`` (images per forward pass), ``device`` (``"auto"``: CUDA when available, else
    ``"cpu"``, ``"cuda"`` or ``"cuda:N"``; CUDA runs in float16), ``allow_download`` (False:
    local files only, the network is never touched) and ``revision`` (a Hub branch, tag or
    commit).

    ``model_id`` is ``model`` as given; ``revision`` is the Hub commit hash when the weights come
    from the Hub cache (a Hub id, or a directory inside ``.../snapshots/<commit>/``), else a
    ``sha256:`` fingerprint of the local safetensors files (``_weights_fingerprint``).
    """

    name = "transformers"

    def __init__(
        self,
        model: str,
        *,
        threshold: float = 0.1,
        text_threshold: float = 0.25,
        batch_size: int = 8,
        device: str = "auto",
        allow_download: bool = False,
        revision: str | None = None,
    ) -> None:
        if not isinstance(model, str | os.PathLike) or not str(model).strip():
            raise DetectorError(f"the transformers detector needs a model directory or Hub id, "
                                f"got {model!r}")
        for label, value in (("threshold", threshold), ("text_threshold", text_threshold)):
            if not (isinstance(value, int | float) and 0.0 <= value <= 1.0):
                raise DetectorError(f"{label} must be a number in [0, 1], got {value!r}")
        if not (isinstance(batch_size, int) and batch_size >= 1):
            raise DetectorError(f"batch_size must be a positive integer, got {batch_size!r}")
        self.threshold = float(threshold)
        self.text_threshold = float(text_threshold)
        self.batch_size = batch_size
        self.model_id = str(model)
        self.revision = None
        self._model = None
        self._processor = None

        torch, transformers = _require_hf()
        self._torch = torch
        self.device = self._resolve_device(torch, device)
        self.dtype = torch.float16 if self.device.startswith("cuda") else torch.float32
        local = self._local_directory(self.model_id)
        load = {"revision": revision, "local_files_only": not allow_download,
                "trust_remote_code": False}

        with _quiet_progress_bars(transformers):
            config, resolved = self._load_config(transformers, local, load)
            model_type = getattr(config, "model_type", None)
            if model_type not in ARCHITECTURES:
                raise DetectorError(
                    f"model {self.model_id!r} is a {model_type!r} model, not a zero-shot detector "
                    f"this backend runs ({', '.join(ARCHITECTURES)})"
                )
            self.model_type: str = model_type
            self.family = ARCHITECTURES[model_type]
            try:
                self._processor = transformers.AutoProcessor.from_pretrained(self.model_id, **load)
                # use_kernels=False: no compiled kernels fetched from the Hub (Grounding DINO's
                # deformable attention would get one on CUDA); the torch code runs everywhere
                self._model = transformers.AutoModelForZeroShotObjectDetection.from_pretrained(
                    self.model_id, use_safetensors=True, use_kernels=False, dtype=self.dtype,
                    **load
                )
            except (OSError, ValueError, KeyError, ImportError) as exc:
                raise DetectorError(
                    f"cannot load {model_type} model {self.model_id!r}: {_first_line(exc)}"
                ) from None
        self._model.to(self.device).eval()

        from transformers.utils.hub import extract_commit_hash

        commit = extract_commit_hash(resolved, None)
        if commit is None and local is not None:
            commit = _weights_fingerprint(local)
        self.revision = commit or revision

    # -- loading helpers ------------------------------------------------------------------------

    @staticmethod
    def _resolve_device(torch: Any, device: str) -> str:
        if device == "auto":
            return "cuda" if torch.cuda.is_available() else "cpu"
        if device == "cpu":
            return device
        if re.fullmatch(r"cuda(:\d+)?", str(device)):
            if not torch.cuda.is_available():
                raise DetectorError(f"device {device!r} asked for, but torch sees no CUDA GPU; "
                                    f"use device='cpu' or 'auto'")
            return device
        raise DetectorError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}")

    @staticmethod
    def _local_directory(model: str) -> Path | None:
        path = Path(model).expanduser()
        if path.exists():
            if not path.is_dir():
                raise DetectorError(f"model {model!r} is a file; give the checkpoint's directory")
            if not (path / "config.json").is_file():
                raise DetectorError(f"model directory {model!r} has no config.json; is it a "
                                    f"transformers checkpoint (save_pretrained)?")
            if not any(path.glob("*.safetensors")):
                raise DetectorError(
                    f"model directory {model!r} has no .safetensors weights, the only ones "
                    f"ovla-data loads; re-save it with transformers 5's save_pretrained"
                )
            return path
        if _looks_like_path(model):
            raise DetectorError(f"model directory {model!r} does not exist")
        return None

    def _load_config(self, transformers: Any, local: Path | None,
                     load: dict[str, Any]) -> tuple[Any, str]:
        """The model's config, and the path its ``config.json`` resolved to (for the commit)."""
        if local is not None:
            resolved = str(local / "config.json")
        else:
            from transformers.utils.hub import cached_file

            try:
                resolved = cached_file(self.model_id, "config.json", revision=load["revision"],
                                       local_files_only=load["local_files_only"])
            except OSError as exc:
                if load["local_files_only"]:
                    raise DetectorError(
                        f"model {self.model_id!r} is neither a local directory nor in the "
                        f"Hugging Face cache; check the path, or pass allow_download=True to "
                        f"fetch it"
                    ) from None
                raise DetectorError(f"cannot fetch model {self.model_id!r}: "
                                    f"{_first_line(exc)}") from None
        try:
            config = transformers.AutoConfig.from_pretrained(self.model_id, **load)
        except (OSError, ValueError, KeyError) as exc:
            raise DetectorError(f"cannot read the config of model {self.model_id!r}: "
                                f"{_first_line(exc)}") from None
        return config, resolved

    # -- the contract ---------------------------------------------------------------------------

    def settings(self) -> dict[str, Any]:
        out: dict[str, Any] = {"threshold": self.threshold}
        if getattr(self, "family", None) == "grounding":
            out["text_threshold"] = self.text_threshold
        out["dtype"] = str(self.dtype).removeprefix("torch.")
        return out

    def close(self) -> None:
        if self._model is not None:
            self._model = None
            self._processor = None
            if self.device.startswith("cuda"):
                self._torch.cuda.empty_cache()

    def detect(self, requests: Sequence[DetectionRequest]) -> list[Detections]:
        if self._model is None:
            raise DetectorError("this transformers detector is closed")
        requests = list(requests)
        for i, request in enumerate(requests):
            if not isinstance(request, DetectionRequest):
                raise DetectorError(f"request {i} is a {type(request).__name__}, "
                                    f"not a DetectionRequest")
        if self.family == "owl":
            return self._detect_owl(requests)
        return self._detect_grounding(requests)

    def pixel_values(self, images: Sequence[np.ndarray]) -> Any:
        """The OWL model's input tensor for RGB uint8 ``images`` (OpenCV for OWLv2 where it
        reproduces the processor, ``owlv2_pixel_values``; else the processor)."""
        fast = owlv2_pixel_values(images, self._processor.image_processor)
        if fast is not None:
            return self._torch.from_numpy(fast)
        from PIL import Image

        return self._processor.image_processor([Image.fromarray(a) for a in images],
                                               return_tensors="pt")["pixel_values"]

    def _pil_images(self, requests: Sequence[DetectionRequest]) -> list[Any]:
        from PIL import Image

        return [Image.fromarray(r.image) for r in requests]

    def _detect_owl(self, requests: list[DetectionRequest]) -> list[Detections]:
        torch = self._torch
        tokenizer = self._processor.tokenizer
        max_length = int(self._model.config.text_config.max_position_embeddings)
        square_pad = self.model_type == "owlv2"
        results: list[Detections] = []
        for start in range(0, len(requests), self.batch_size):
            batch = requests[start:start + self.batch_size]
            most = max(len(r.queries) for r in batch)
            # pad each query list with blank " " queries, as Owlv2Processor does; their logit
            # columns are dropped again in owl_to_detections (trap 1)
            texts = [q for r in batch for q in (*r.queries, *[" "] * (most - len(r.queries)))]
            text = tokenizer(texts, padding="max_length", truncation=True, max_length=max_length,
                             return_tensors="pt")
            pixels = self.pixel_values([r.image for r in batch])
            with torch.inference_mode():
                out = self._model(input_ids=text["input_ids"].to(self.device),
                                  attention_mask=text["attention_mask"].to(self.device),
                                  pixel_values=pixels.to(self.device, self.dtype))
            logits = out.logits.float().cpu().numpy()
            boxes = out.pred_boxes.float().cpu().numpy()
            for i, request in enumerate(batch):
                results.append(owl_to_detections(
                    logits[i], boxes[i], len(request.queries), request.width, request.height,
                    square_pad=square_pad, threshold=self.threshold))
        return results

    def _grounding_parts(self, requests: list[DetectionRequest]) -> list[_Prompt]:
        """Split each request's queries into prompts that fit the model's text length.

        One ``_Prompt`` each; most requests need one, a long vocabulary several (each answered
        in its own pass over the image, its query ids offset back into the request's).
        """
        tokenizer = self._processor.tokenizer
        budget = int(self._model.config.max_text_len) - 2  # [CLS] and [SEP]
        parts = []
        for index, request in enumerate(requests):
            names = [_grounding_name(q) for q in request.queries]
            lengths = [len(ids) + 1 for ids in  # + 1 for the "." after each query
                       tokenizer(names, add_special_tokens=False)["input_ids"]]
            first, used = 0, 0
            for q, length in enumerate(lengths):
                if length > budget:
                    raise DetectorError(
                        f"query {request.queries[q]!r} is {length - 1} tokens, more than "
                        f"{self.model_id!r} reads in one prompt ({budget} with separators)")
                if used + length > budget:
                    parts.append((index, first, *grounding_prompt(request.queries[first:q])))
                    first, used = q, 0
                used += length
            parts.append((index, first, *grounding_prompt(request.queries[first:])))
        return parts

    def _detect_grounding(self, requests: list[DetectionRequest]) -> list[Detections]:
        torch = self._torch
        tokenizer = self._processor.tokenizer
        parts = self._grounding_parts(requests)
        answers: list[list[Detections]] = [[] for _ in requests]
        for start in range(0, len(parts), self.batch_size):
            batch = parts[start:start + self.batch_size]
            text = tokenizer([prompt for _, _, prompt, _ in batch], padding="longest",
                             return_offsets_mapping=True, return_tensors="pt")
            offsets = text.pop("offset_mapping").tolist()
            images = self._processor.image_processor(
                self._pil_images([requests[index] for index, *_ in batch]), return_tensors="pt")
            inputs = {k: v.to(self.device) for k, v in text.items()}
            inputs["pixel_values"] = images["pixel_values"].to(self.device, self.dtype)
            if "pixel_mask" in images:
                inputs["pixel_mask"] = images["pixel_mask"].to(self.device)
            with torch.inference_mode():
                out = self._model(**inputs)
            probs = torch.sigmoid(out.logits.float()).cpu().numpy()
            boxes = out.pred_boxes.float().cpu().numpy()
            for i, (index, first, _, spans) in enumerate(batch):
                request = requests[index]
                found = grounding_to_detections(
                    probs[i], boxes[i], token_queries(offsets[i], spans), request.width,
                    request.height, threshold=self.threshold, text_threshold=self.text_threshold)
                answers[index].append(Detections(found.xyxy, found.scores,
                                                 found.query_ids + first))
        return [self._merge(found) for found in answers]

    @staticmethod
    def _merge(parts: list[Detections]) -> Detections:
        if len(parts) == 1:
            return parts[0]
        return Detections(np.concatenate([p.xyxy for p in parts]),
                          np.concatenate([p.scores for p in parts]),
                          np.concatenate([p.query_ids for p in parts])).sorted()
