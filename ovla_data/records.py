"""The records every stage reads and writes: rows of shard sets and their manifests.

Rows are pydantic models; the Parquet schema of a shard set is derived from its row model by
``arrow_schema`` (so the two never drift), and ``schemas/*.json`` is generated from the models by
``python -m ovla_data.records --write-schemas`` (a test fails when they drift).

Geometry is canonical: a ``Box`` is float pixel xyxy on the original image, and every row that
holds a box also holds that image's width and height. Rendered strings (0-1000, resized pixels,
bins) are made from it by ``ovla_data.templates`` when mixing or exporting, never stored alone.
"""

from __future__ import annotations

import builtins
import hashlib
import json
import sys
import types
import typing
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ovla_data.errors import ShardSetError

CODEBASE_VERSION = "1.0"
"""Version of the shard-set layout; readers refuse other major versions with the fix."""


class Record(BaseModel):
    """Base of all records: strict about unknown fields, so a typo is an error, not data loss."""

    model_config = ConfigDict(extra="forbid")


class Box(Record):
    """One box in float pixels, xyxy, on the original image (origin top-left, pixel edges)."""

    x1: float
    y1: float
    x2: float
    y2: float

    @classmethod
    def from_xyxy(cls, xyxy: typing.Sequence[float]) -> Box:
        """Build from any 4-sequence (list, tuple, numpy row) of pixel xyxy."""
        x1, y1, x2, y2 = (float(v) for v in xyxy)
        return cls(x1=x1, y1=y1, x2=x2, y2=y2)

    def xyxy(self) -> tuple[float, float, float, float]:
        return (self.x1, self.y1, self.x2, self.y2)


class Image(Record):
    """An encoded image (JPEG or PNG bytes) as Hugging Face ``datasets`` stores an ``Image``."""

    bytes: builtins.bytes
    path: str | None = None


class Candidate(Record):
    """One detector candidate: a pixel xyxy box, its score in [0, 1] and the query it answers."""

    box: Box
    score: float
    query: str


class Provenance(Record):
    """Where a final box came from: ``sim`` (ground truth), ``model`` or ``human``.

    One flat record rather than a union so it stores as one Parquet struct; the validator keeps
    the fields each source needs.
    """

    source: Literal["sim", "model", "human"]
    detector: str | None = None
    model_id: str | None = None
    revision: str | None = None
    prompt: str | None = None
    score: float | None = None
    threshold: float | None = None
    auto_accept: float | None = None
    reviewer: str | None = None
    decided_at: str | None = None
    replaced: Box | None = None

    @model_validator(mode="after")
    def _fields_of_source(self) -> Provenance:
        if self.source == "model" and not self.detector:
            raise ValueError("model provenance needs the detector's name")
        if self.source == "human" and not (self.reviewer and self.decided_at):
            raise ValueError("human provenance needs the reviewer and the time of the decision")
        return self


class SimTruth(Record):
    """Exact ground truth of one object in one rendered camera image.

    ``modal`` is the visible box (extent of the instance mask), ``amodal`` the full box
    (projection of every mesh vertex, clipped to the image); both pixel xyxy, None when empty.
    ``visibility`` is visible pixels over the pixels of the object rendered alone (0-1).
    ``mask_png`` is the instance mask as a 1-bit PNG of the image's size. Intrinsics are
    (fx, fy, cx, cy) in pixels, OpenCV convention; poses are row-major 4x4 in metres.
    """

    object: str
    modal: Box | None = None
    amodal: Box | None = None
    visibility: float
    mask_png: builtins.bytes | None = None
    intrinsics: list[float]
    world_from_camera: list[float]
    world_from_object: list[float]


AnnotationStatus = Literal[
    "captured", "auto", "needs_review", "accepted", "corrected", "rejected", "not_visible"
]


class CapturedImage(Record):
    """An image-text capture of one object: a phone photo, a camera snapshot or a sim render.

    ``source`` is ``phone``, ``camera:<name>`` or ``sim``; ``width`` and ``height`` are the
    stored image's, in pixels. ``quality_flags`` are reasons a capture check raised (blur,
    exposure, near-duplicate, too small): flagged rows are kept unless the user drops them.
    """

    sample_id: str
    object: str
    source: str
    camera: str | None = None
    image: Image
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    original_path: str | None = None
    quality_flags: list[str] = Field(default_factory=list)
    truth: SimTruth | None = None

    def iter_boxes(self) -> Iterator[tuple[str, Box, int, int]]:
        """Every box in the row as (where, box, width, height), for validation."""
        if self.truth is not None:
            for name in ("modal", "amodal"):
                box = getattr(self.truth, name)
                if box is not None:
                    yield f"truth.{name}", box, self.width, self.height


class RobotStep(Record):
    """One step of a robot episode: instruction, state, action and the chosen cameras' frames.

    ``cameras``, ``images``, ``widths``, ``heights`` and ``truth`` (sim only, else empty) are
    aligned lists, one entry per camera. ``object`` is the instruction's target, parsed with the
    instruction patterns or taken from an object map (``object_from``), None when unparsed.
    """

    sample_id: str
    dataset: str
    episode_id: str
    frame_index: int = Field(ge=0)
    timestamp: float
    instruction: str
    object: str | None = None
    object_from: Literal["instruction", "map", "sim", "none"] = "instruction"
    state: list[float]
    action: list[float]
    cameras: list[str]
    images: list[Image]
    widths: list[int]
    heights: list[int]
    annotated_camera: str | None = None
    truth: list[SimTruth | None] = Field(default_factory=list)
    flags: list[str] = Field(default_factory=list)

    @model_validator(mode="after")
    def _aligned_cameras(self) -> RobotStep:
        n = len(self.cameras)
        lengths = {len(self.images), len(self.widths), len(self.heights)}
        if lengths != {n} or (self.truth and len(self.truth) != n):
            raise ValueError(
                f"cameras, images, widths, heights (and truth) must align: {n} cameras, "
                f"{len(self.images)} images, {len(self.widths)} widths, "
                f"{len(self.heights)} heights, {len(self.truth)} truths"
            )
        if self.annotated_camera is not None and self.annotated_camera not in self.cameras:
            raise ValueError(
                f"annotated camera {self.annotated_camera!r} is not one of {self.cameras}"
            )
        return self

    def camera_index(self, camera: str | None = None) -> int:
        """Index of ``camera`` (default: the annotated camera) in the aligned lists."""
        name = camera or self.annotated_camera
        if name is None or name not in self.cameras:
            raise ShardSetError(f"camera {name!r} is not one of this step's {self.cameras}")
        return self.cameras.index(name)

    def iter_boxes(self) -> Iterator[tuple[str, Box, int, int]]:
        for i, truth in enumerate(self.truth):
            if truth is None:
                continue
            for name in ("modal", "amodal"):
                box = getattr(truth, name)
                if box is not None:
                    yield f"truth[{self.cameras[i]}].{name}", box, self.widths[i], self.heights[i]


class Annotation(Record):
    """What annotate adds to a row and review finalises.

    ``candidates`` are the detector's top-K; ``box`` is the chosen or decided box (pixel xyxy on
    the annotated image) with its ``provenance``; ``status`` says who accepted it; ``reasons``
    say why a row needs review.
    """

    candidates: list[Candidate] = Field(default_factory=list)
    box: Box | None = None
    provenance: Provenance | None = None
    status: AnnotationStatus = "captured"
    reasons: list[str] = Field(default_factory=list)


class AnnotatedImage(Annotation, CapturedImage):
    """A captured image with detector candidates, a chosen box and a review status."""

    def iter_boxes(self) -> Iterator[tuple[str, Box, int, int]]:
        yield from CapturedImage.iter_boxes(self)
        for i, cand in enumerate(self.candidates):
            yield f"candidates[{i}]", cand.box, self.width, self.height
        if self.box is not None:
            yield "box", self.box, self.width, self.height


class AnnotatedRobotStep(Annotation, RobotStep):
    """A robot step whose target is boxed in the annotated camera.

    ``box_origin`` is ``detected`` on keyframes, ``propagated`` between them, ``none`` when the
    target is not visible (an explicit empty reasoning, never a stale box).
    """

    box_origin: Literal["detected", "propagated", "none"] | None = None
    keyframe: bool = False

    def iter_boxes(self) -> Iterator[tuple[str, Box, int, int]]:
        yield from RobotStep.iter_boxes(self)
        if self.annotated_camera is None:
            return
        i = self.camera_index()
        for k, cand in enumerate(self.candidates):
            yield f"candidates[{k}]", cand.box, self.widths[i], self.heights[i]
        if self.box is not None:
            yield "box", self.box, self.widths[i], self.heights[i]


class ReviewDecision(Record):
    """One human decision, one line of the append-only corrections log (JSON lines).

    ``box`` is the decided pixel xyxy box (accept, choose, edit), ``replaced`` the model box it
    replaces; ``decided_at`` is ISO 8601 UTC.
    """

    sample_id: str
    action: Literal["accept", "reject", "choose", "edit", "not_visible", "undo"]
    box: Box | None = None
    candidate: int | None = None
    replaced: Box | None = None
    reason: str | None = None
    reviewer: str
    decided_at: str


# ---- manifests -----------------------------------------------------------------------------


class ShardFile(Record):
    """One Parquet file of a shard set: path relative to the set, row count, size, sha256."""

    path: str
    rows: int = Field(ge=0)
    bytes: int = Field(ge=0)
    sha256: str


class ParentRef(Record):
    """A shard set this one was made from: its path and its manifest's sha256 at the time."""

    path: str
    manifest_sha256: str
    kind: str


class CreatedBy(Record):
    """The tool, version and command line that made a shard set, and when (ISO 8601 UTC)."""

    tool: str = "ovla-data"
    version: str
    command: str
    created_at: str


class QuarantineEntry(Record):
    """An input that was not ingested, and why (truncated, not an image, too large...)."""

    path: str
    reason: str


ShardSetKind = Literal["image", "robot_step", "mixed"]


class ShardSetManifest(BaseModel):
    """``manifest.json`` of a shard set, written last and atomically: no manifest, no set.

    Unknown keys (from a newer writer) are ignored with a warning; another major
    ``codebase_version`` is a named error that says how to fix it.
    """

    model_config = ConfigDict(extra="ignore")

    codebase_version: str = CODEBASE_VERSION
    kind: ShardSetKind
    row_model: str
    schema_fingerprint: str
    num_rows: int = Field(ge=0)
    files: list[ShardFile]
    parents: list[ParentRef] = Field(default_factory=list)
    created_by: CreatedBy
    quarantine: list[QuarantineEntry] = Field(default_factory=list)
    info: dict[str, Any] = Field(default_factory=dict)

    @field_validator("codebase_version")
    @classmethod
    def _known_version(cls, value: str) -> str:
        if value.split(".")[0] != CODEBASE_VERSION.split(".")[0]:
            raise ValueError(
                f"shard set has codebase_version {value}, this ovla-data reads "
                f"{CODEBASE_VERSION}: install the ovla-data version that wrote it"
            )
        return value

    @model_validator(mode="before")
    @classmethod
    def _warn_unknown(cls, data: Any) -> Any:
        if isinstance(data, dict):
            unknown = sorted(set(data) - set(cls.model_fields))
            if unknown:
                warnings.warn(f"manifest keys unknown to this version ignored: {unknown}",
                              stacklevel=2)
        return data


# ---- registry, ids, arrow schema ----------------------------------------------------------

ROW_MODELS: dict[str, type[Record]] = {
    cls.__name__: cls
    for cls in (CapturedImage, AnnotatedImage, RobotStep, AnnotatedRobotStep)
}
"""Row models by name, as a manifest's ``row_model`` names them."""

ROW_KINDS: dict[str, ShardSetKind] = {
    "CapturedImage": "image",
    "AnnotatedImage": "image",
    "RobotStep": "robot_step",
    "AnnotatedRobotStep": "robot_step",
}

SCHEMA_MODELS: dict[str, type[BaseModel]] = {
    **ROW_MODELS,
    "ReviewDecision": ReviewDecision,
    "ShardSetManifest": ShardSetManifest,
}
"""Every model whose JSON Schema lives in ``schemas/``."""


LAZY_ROW_MODELS: dict[str, str] = {"MixedSample": "ovla_data.mix.sample"}
"""Row models that live in a stage's package, by name -> the module that registers them; imported
when a manifest names one (and for the JSON Schemas), so ``import ovla_data.records`` stays
light."""


def _import_lazy_row_models() -> None:
    import importlib

    for module in dict.fromkeys(LAZY_ROW_MODELS.values()):
        importlib.import_module(module)


def register_row_model(cls: type[Record], kind: ShardSetKind) -> type[Record]:
    """Add a row model (e.g. mixed samples) so manifests can name it."""
    ROW_MODELS[cls.__name__] = cls
    ROW_KINDS[cls.__name__] = kind
    SCHEMA_MODELS[cls.__name__] = cls
    return cls


def row_model(name: str) -> type[Record]:
    """The row model a manifest names; an unknown name is a ShardSetError."""
    if name not in ROW_MODELS and name in LAZY_ROW_MODELS:
        _import_lazy_row_models()
    try:
        return ROW_MODELS[name]
    except KeyError:
        raise ShardSetError(
            f"unknown row model {name!r}; known: {', '.join(sorted(ROW_MODELS))}"
        ) from None


def make_sample_id(*parts: str | builtins.bytes) -> str:
    """A stable id derived from content: 20 hex digits of sha256 over length-prefixed parts.

    Examples:
        >>> make_sample_id("phone", "apple", b"...jpeg bytes...") == make_sample_id(
        ...     "phone", "apple", b"...jpeg bytes...")
        True
    """
    digest = hashlib.sha256()
    for part in parts:
        data = part.encode("utf-8") if isinstance(part, str) else part
        digest.update(len(data).to_bytes(8, "little"))
        digest.update(data)
    return digest.hexdigest()[:20]


def _unwrap_optional(annotation: Any) -> tuple[Any, bool]:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) != 1:
            raise TypeError(f"unions other than Optional cannot be stored: {annotation}")
        return args[0], True
    return annotation, False


def _arrow_type(annotation: Any):
    import pyarrow as pa

    origin = typing.get_origin(annotation)
    if annotation is str or origin is Literal:
        return pa.string()
    if annotation is bool:
        return pa.bool_()
    if annotation is int:
        return pa.int64()
    if annotation is float:
        return pa.float64()
    if annotation is builtins.bytes:
        return pa.binary()
    if origin is list:
        (item,) = typing.get_args(annotation)
        item, _ = _unwrap_optional(item)
        return pa.list_(_arrow_type(item))
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return pa.struct(_arrow_fields(annotation))
    raise TypeError(f"no Parquet type for {annotation!r}")


def _arrow_fields(model: type[BaseModel]) -> list:
    import pyarrow as pa

    return [
        pa.field(name, _arrow_type(_unwrap_optional(info.annotation)[0]))
        for name, info in model.model_fields.items()
    ]


def _hf_feature(annotation: Any) -> Any:
    """The Hugging Face ``datasets`` feature (as JSON) for a field annotation."""
    annotation, _ = _unwrap_optional(annotation)
    origin = typing.get_origin(annotation)
    if annotation is Image:
        return {"_type": "Image"}
    if origin is list:
        (item,) = typing.get_args(annotation)
        item, _ = _unwrap_optional(item)
        if isinstance(item, type) and issubclass(item, BaseModel) and item is not Image:
            return [_hf_feature(item)]
        return {"feature": _hf_feature(item), "_type": "Sequence"}
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return {name: _hf_feature(f.annotation) for name, f in annotation.model_fields.items()}
    dtype = str(_arrow_type(annotation))
    return {"dtype": {"double": "float64"}.get(dtype, dtype), "_type": "Value"}


def arrow_schema(model: type[BaseModel]):
    """The explicit ``pyarrow.Schema`` of a row model, with Hugging Face feature metadata.

    Every Arrow field is nullable, as Hugging Face ``datasets`` makes them (it only honours
    the metadata of fields whose Arrow type matches its own); the row model enforces which
    values are required, when a row is written.

    ``Image`` fields become ``struct<bytes: binary, path: string>`` and the ``huggingface``
    schema metadata marks them (and lists of them) as images, so
    ``datasets.load_dataset("parquet", ...)`` decodes them.
    """
    import pyarrow as pa

    features = {name: _hf_feature(f.annotation) for name, f in model.model_fields.items()}
    metadata = {"huggingface": json.dumps({"info": {"features": features}})}
    return pa.schema(_arrow_fields(model), metadata=metadata)


def schema_fingerprint(schema) -> str:
    """sha256 (16 hex digits) of a schema's field names, types and nullability, not metadata."""
    def describe(field) -> list:
        import pyarrow as pa

        t = field.type
        if pa.types.is_struct(t):
            inner: Any = [describe(t.field(i)) for i in range(t.num_fields)]
        elif pa.types.is_list(t) or pa.types.is_large_list(t):
            inner = describe(t.value_field)[1:]  # Parquet renames list items "element"
        else:
            inner = str(t)
        return [field.name, inner, field.nullable]

    canonical = json.dumps([describe(f) for f in schema], separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def json_schemas() -> dict[str, dict]:
    """JSON Schema of every stored model, by file name (``<Model>.json``)."""
    _import_lazy_row_models()
    return {f"{name}.json": model.model_json_schema() for name, model in SCHEMA_MODELS.items()}


def render_schema_file(schema: dict) -> str:
    return json.dumps(schema, indent=2, sort_keys=True) + "\n"


def write_schemas(directory: Path) -> list[Path]:
    """Regenerate ``schemas/*.json`` from the models; returns the files written."""
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for filename, schema in json_schemas().items():
        path = directory / filename
        tmp = path.with_name(f".{filename}.tmp")
        tmp.write_text(render_schema_file(schema), encoding="utf-8")
        tmp.replace(path)
        written.append(path)
    return written


def _main(argv: list[str]) -> int:
    import argparse

    from ovla_data._resources import schemas_dir

    parser = argparse.ArgumentParser(prog="python -m ovla_data.records")
    parser.add_argument("--write-schemas", nargs="?", const=None, default=False,
                        metavar="DIR", help="regenerate the JSON Schemas (default: schemas/)")
    args = parser.parse_args(argv)
    if args.write_schemas is False:
        parser.print_help()
        return 1
    directory = Path(args.write_schemas) if args.write_schemas else schemas_dir()
    # run as __main__, this file is not the module that lazily imported row models register in
    from ovla_data import records

    for path in records.write_schemas(directory):
        sys.stdout.write(f"wrote {path}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main(sys.argv[1:]))
