"""The mixture spec: which shard sets are mixed, in which ratio, for how long, rendered how.

A spec is a TOML file (``mixture.toml``) validated by the pydantic models below, or the same
models built from command-line flags for the simple case (one robot set, one image-text set, a
ratio). Every problem is a one-line ``MixSpecError`` that names the key and the fix::

    seed = 0
    length = "anchor-epoch"     # or a number of samples
    [[source]]
    name = "robot"
    path = "data/robot-annotated"
    weight = 10
    anchor = true               # one pass over this source defines an epoch
    [[source]]
    name = "vl"
    path = "data/vl-reviewed"
    weight = 1
    template = "qwen2-vl"       # how its boxes become text

Relative ``path``s are resolved against the spec file's folder. Which rows of a source are
usable is decided by their review status (``include_status``): image-text rows count when
``auto``, ``accepted`` or ``corrected`` (``rejected``, ``needs_review``, ``not_visible`` and
un-annotated ``captured`` rows are left out); robot steps also keep ``not_visible`` steps, whose
reasoning is the explicit empty string.
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ovla_data.errors import OvlaError
from ovla_data.records import AnnotationStatus

__all__ = [
    "ANCHOR_EPOCH",
    "DEFAULT_IMAGE_STATUSES",
    "DEFAULT_ROBOT_STATUSES",
    "MixSpecError",
    "MixtureSpec",
    "SourceSpec",
    "load_spec",
    "parse_length",
    "parse_ratio",
    "spec_from_dict",
    "spec_from_flags",
]

ANCHOR_EPOCH = "anchor-epoch"
"""``length`` meaning: the epoch ends with the anchor's ``R``-th sample, ``R`` its usable rows
(with ``weight_by = "sample"`` that is every anchor row exactly once)."""

DEFAULT_IMAGE_STATUSES: tuple[AnnotationStatus, ...] = ("auto", "accepted", "corrected")
"""Review statuses whose image-text rows are mixed by default (their box is trusted)."""

DEFAULT_ROBOT_STATUSES: tuple[AnnotationStatus, ...] = ("auto", "accepted", "corrected",
                                                         "not_visible")
"""Review statuses whose robot steps are mixed by default; ``not_visible`` steps get an empty
reasoning (the step's action is still a demonstration)."""

SHUFFLE_BYTES = 24 * 2**20
"""Default shuffle window of a source, in stored bytes (see ``shuffle_block``)."""

SHUFFLE_ROWS = (256, 16384)
"""Bounds of the default shuffle window, in rows."""

_NAME = re.compile(r"\A[A-Za-z0-9][A-Za-z0-9_.-]*\Z")


class MixSpecError(OvlaError):
    """A mixture spec (or the sets it names) that cannot be mixed as asked."""


class SourceSpec(BaseModel):
    """One shard set of the mixture and how it is drawn and rendered."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(description="Short name, unique in the spec (letters, digits, _ . -).")
    path: Path = Field(description="The shard set (absolute, or relative to the spec file).")
    weight: float = Field(description="Share of the mixture: weight / sum of weights.")
    anchor: bool = Field(False, description="One pass over this source defines an epoch.")
    template: str | None = Field(None, description="Grounding template (default: the spec's).")
    weight_by: Literal["sample", "episode"] = Field(
        "sample", description="Robot sources: 'episode' picks an episode, then a frame.")
    include_status: tuple[AnnotationStatus, ...] | None = Field(
        None, description="Review statuses whose rows are used (default by kind).")
    paraphrase: bool = Field(False, description="Image-text questions drawn from the pool.")

    @field_validator("name")
    @classmethod
    def _name(cls, value: str) -> str:
        if not _NAME.match(value):
            raise ValueError(f"name {value!r} must be letters, digits, '_', '.' or '-'")
        return value

    @field_validator("weight")
    @classmethod
    def _weight(cls, value: float) -> float:
        if not math.isfinite(value) or value <= 0:
            raise ValueError(f"weight must be a positive number, got {value:g}")
        return value

    @field_validator("include_status")
    @classmethod
    def _statuses(cls, value: tuple[str, ...] | None) -> tuple[str, ...] | None:
        if value is not None and not value:
            raise ValueError("include_status is empty: no row would be used")
        return value


class MixtureSpec(BaseModel):
    """The whole mixture: its sources, the seed and the length of an epoch."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    seed: int = Field(0, description="Seed of every permutation (same seed, same sequence).")
    length: Literal["anchor-epoch"] | int = Field(
        ANCHOR_EPOCH, description="Samples per epoch, or 'anchor-epoch'.")
    template: str | None = Field(None, description="Grounding template of every source.")
    shuffle_block: int | None = Field(
        None, ge=1, description="Rows of a source shuffled together (default: about 24 MiB "
                                "of its rows, 256 to 16384).")
    sources: tuple[SourceSpec, ...] = Field(alias="source", min_length=1)

    @model_validator(mode="before")
    @classmethod
    def _all_zero(cls, data: Any) -> Any:
        if isinstance(data, dict):
            sources = data.get("source", data.get("sources"))
            if isinstance(sources, list) and sources and all(
                isinstance(s, dict) and isinstance(s.get("weight"), (int, float))
                and not isinstance(s.get("weight"), bool) and s.get("weight") == 0
                for s in sources
            ):
                raise ValueError("all weights are zero: give every source a positive weight")
        return data

    @field_validator("length")
    @classmethod
    def _length(cls, value: Any) -> Any:
        if isinstance(value, int) and value < 1:
            raise ValueError(f"length must be 'anchor-epoch' or at least 1 sample, got {value}")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> MixtureSpec:
        names = [s.name for s in self.sources]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"source names must be unique; {dupes[0]!r} is used twice")
        anchors = [s.name for s in self.sources if s.anchor]
        if len(anchors) > 1:
            raise ValueError(f"only one source can be the anchor; {anchors} are")
        if self.length == ANCHOR_EPOCH and not anchors:
            raise ValueError("length = 'anchor-epoch' needs one source with anchor = true "
                             "(or give length = a number of samples)")
        named = {s.template for s in self.sources if s.template is not None}
        if self.template is not None:
            named.add(self.template)
        if len(named) > 1:
            raise ValueError(
                f"sources use different grounding templates {sorted(named)}: co-training "
                "needs one shared format; set one top-level template")
        return self

    @property
    def anchor(self) -> SourceSpec | None:
        return next((s for s in self.sources if s.anchor), None)

    def grounding_template(self) -> str:
        """The template every source renders with (the one named, else the default)."""
        from ovla_data.templates import DEFAULT_TEMPLATE

        named = [s.template for s in self.sources if s.template is not None]
        return self.template or (named[0] if named else DEFAULT_TEMPLATE)

    def with_overrides(self, *, seed: int | None = None,
                       length: str | int | None = None) -> MixtureSpec:
        """This spec with command-line values in place of the file's (flag > file > default)."""
        data = self.model_dump(by_alias=True)
        if seed is not None:
            data["seed"] = seed
        if length is not None:
            data["length"] = parse_length(length)
        return spec_from_dict(data, where="options")

    def canonical(self) -> dict[str, Any]:
        """The spec as plain JSON types (paths as strings), as manifests record it."""
        return self.model_dump(mode="json", by_alias=True)


def _one_line(err: ValidationError, where: str, data: Any) -> str:
    first = err.errors()[0]
    loc = list(first["loc"])
    parts = []
    for i, part in enumerate(loc):
        if part == "source" and i + 1 < len(loc) and isinstance(loc[i + 1], int):
            continue
        if isinstance(part, int) and i > 0 and loc[i - 1] == "source":
            name = None
            if isinstance(data, dict) and isinstance(data.get("source"), list):
                items = data["source"]
                if part < len(items) and isinstance(items[part], dict):
                    name = items[part].get("name")
            parts.append(f"source[{part}]" + (f" ({name})" if name else ""))
            continue
        parts.append(str(part))
    key = ".".join(parts)
    msg = first["msg"].removeprefix("Value error, ")
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
    elif first["type"] == "missing":
        msg = "missing key"
    return f"{where}: {key + ': ' if key else ''}{msg}"


def spec_from_dict(data: dict[str, Any], *, where: str = "mixture spec",
                   base: Path | None = None) -> MixtureSpec:
    """Validate a spec given as a dict (TOML's shape: ``source`` is the list of sources).

    Relative source paths are resolved against ``base`` when given.
    """
    if not isinstance(data, dict):
        raise MixSpecError(f"{where}: expected a table of keys, got {type(data).__name__}")
    try:
        spec = MixtureSpec.model_validate(data)
    except ValidationError as err:
        raise MixSpecError(_one_line(err, where, data)) from None
    if base is not None:
        sources = tuple(s if s.path.is_absolute() else s.model_copy(update={"path": base / s.path})
                        for s in spec.sources)
        spec = spec.model_copy(update={"sources": sources})
    return spec


def load_spec(path: str | Path) -> MixtureSpec:
    """Read and validate ``mixture.toml``; relative paths are relative to its folder."""
    path = Path(path)
    if not path.is_file():
        raise MixSpecError(f"{path}: no such mixture spec file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise MixSpecError(f"{path}: not valid TOML: {err}") from None
    return spec_from_dict(data, where=str(path), base=path.resolve().parent)


def parse_length(value: str | int) -> str | int:
    """``"anchor-epoch"`` or a positive number of samples (from a flag or a file)."""
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    text = str(value).strip().replace("_", "")
    if text == ANCHOR_EPOCH:
        return ANCHOR_EPOCH
    try:
        return int(text)
    except ValueError:
        raise MixSpecError(f"length must be 'anchor-epoch' or a number of samples, "
                           f"got {value!r}") from None


def parse_ratio(text: str) -> tuple[float, float]:
    """``"10:1"`` -> (10.0, 1.0): robot weight, image-text weight."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        robot, vl = (float(p) for p in parts)
    except ValueError:
        raise MixSpecError(f"--ratio must be ROBOT:IMAGE_TEXT such as 10:1, got {text!r}") \
            from None
    return robot, vl


def spec_from_flags(*, robot: Path | None, vl: Path | None, ratio: str = "10:1",
                    seed: int = 0, length: str | int | None = None,
                    template: str | None = None,
                    include_status: tuple[str, ...] | None = None,
                    weight_by: str = "sample") -> MixtureSpec:
    """The simple case: one robot set (the anchor) and one image-text set at ``ratio``."""
    if robot is None and vl is None:
        raise MixSpecError("give a mixture spec file, or --robot and/or --vl shard sets")
    robot_weight, vl_weight = parse_ratio(ratio)
    sources: list[dict[str, Any]] = []
    if robot is not None:
        sources.append({"name": "robot", "path": str(robot), "weight": robot_weight,
                        "anchor": True, "weight_by": weight_by})
    if vl is not None:
        entry: dict[str, Any] = {"name": "vl", "path": str(vl), "weight": vl_weight,
                                 "anchor": robot is None}
        if include_status:
            entry["include_status"] = list(include_status)
        sources.append(entry)
    data: dict[str, Any] = {"seed": seed, "source": sources}
    if template is not None:
        data["template"] = template
    if length is not None:
        data["length"] = parse_length(length)
    return spec_from_dict(data, where="options")
