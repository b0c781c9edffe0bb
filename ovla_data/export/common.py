"""What every export shares: reading a mixed set, the output folder, image files, JSON writers.

An export reads a mixed shard set (``ovla-data mix`` output) in order and writes one trainer's
format into a new folder. The folder gets ``export.json`` (format, source set, counts) last;
``--overwrite`` only ever clears a folder that holds one, so an export never deletes anything
it did not write.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ovla_data.errors import OvlaError
from ovla_data.shards import ShardReader, utc_now, write_atomic

__all__ = [
    "EXPORT_MANIFEST",
    "ExportError",
    "ExportSummary",
    "ImageFiles",
    "JsonListWriter",
    "image_suffix",
    "iter_rows_of_kind",
    "open_mixed",
    "prepare_export_dir",
    "text_pair",
]

EXPORT_MANIFEST = "export.json"


class ExportError(OvlaError):
    """An export that cannot be written as asked."""


@dataclass
class ExportSummary:
    """What an export wrote (also saved as ``export.json`` in the output folder)."""

    format: str
    out: str
    source: str
    rows_read: int = 0
    samples: int = 0
    images: int = 0
    episodes: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def skip(self, reason: str, n: int = 1) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + n

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def open_mixed(directory: str | Path) -> ShardReader:
    """The mixed shard set at ``directory`` (any other kind of set is an ``ExportError``)."""
    reader = ShardReader(directory)
    if reader.manifest.row_model != "MixedSample":
        raise ExportError(
            f"{directory} holds {reader.manifest.row_model} rows; export reads a mixed set: "
            "run ovla-data mix first")
    return reader


def prepare_export_dir(out: str | Path, *, overwrite: bool = False) -> Path:
    """Make ``out`` ready: new or empty, or (with ``overwrite``) a previous export's folder."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not (out / EXPORT_MANIFEST).is_file():
            raise ExportError(f"{out} is not empty and holds no earlier export: choose a new "
                              "or empty output directory")
        if not overwrite:
            raise ExportError(f"{out} already holds an export: pass --overwrite to replace it")
        for entry in out.iterdir():
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
    out.mkdir(parents=True, exist_ok=True)
    return out


def finish_export(summary: ExportSummary, reader: ShardReader, **extra: Any) -> ExportSummary:
    """Write ``export.json`` (last: a folder without it is an unfinished export)."""
    content = {**summary.to_dict(), "created_at": utc_now(),
               "mixed_manifest_sha256": reader.manifest_sha256(),
               "mixture": {k: reader.manifest.info.get("mixture", {}).get(k)
                           for k in ("spec_hash", "seed", "length", "weights", "counts")},
               **extra}
    write_atomic(Path(summary.out) / EXPORT_MANIFEST,
                 json.dumps(content, indent=2, ensure_ascii=False) + "\n")
    return summary


def image_suffix(data: bytes) -> str:
    """``.jpg`` or ``.png`` by the bytes' signature (other encodings are refused)."""
    if data[:3] == b"\xff\xd8\xff":
        return ".jpg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return ".png"
    raise ExportError("an image of the mixed set is neither JPEG nor PNG; trainers read "
                      "image files by their suffix")


class ImageFiles:
    """Writes each distinct image once under ``out/images/<source>/`` and returns its path
    relative to ``out`` (a row seen on several passes shares its file)."""

    def __init__(self, out: Path, folder: str = "images") -> None:
        self.out = out
        self.folder = folder
        self.written: dict[tuple[str, str, str], str] = {}

    def path(self, sample: dict, camera_index: int) -> str:
        camera = sample["cameras"][camera_index]
        key = (sample["source"], sample["source_sample_id"], camera)
        rel = self.written.get(key)
        if rel is not None:
            return rel
        data = sample["images"][camera_index]["bytes"]
        stem = sample["source_sample_id"]
        if sample["kind"] == "robot_step":
            stem = f"{stem}-{camera}"
        rel = f"{self.folder}/{sample['source']}/{stem}{image_suffix(data)}"
        target = self.out / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
        self.written[key] = rel
        return rel

    def __len__(self) -> int:
        return len(self.written)


class JsonListWriter:
    """Streams items into a JSON list (or JSON lines) file, renamed into place on close."""

    def __init__(self, path: Path, *, lines: bool = False) -> None:
        self.path = path
        self.lines = lines
        self.count = 0
        self._tmp = path.with_name(f".{path.name}.tmp")
        self._file = open(self._tmp, "w", encoding="utf-8")  # noqa: SIM115
        if not lines:
            self._file.write("[")

    def write(self, item: Any) -> None:
        text = json.dumps(item, ensure_ascii=False)
        if self.lines:
            self._file.write(text + "\n")
        else:
            self._file.write(("\n" if self.count == 0 else ",\n") + text)
        self.count += 1

    def close(self) -> None:
        if not self.lines:
            self._file.write("\n]\n" if self.count else "]\n")
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._tmp.replace(self.path)

    def abort(self) -> None:
        self._file.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> JsonListWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def iter_samples(reader: ShardReader, columns: Sequence[str] | None = None) -> Iterator[dict]:
    """The mixed set's rows in sequence order (as dicts)."""
    yield from reader.iter_rows(columns)


def iter_rows_of_kind(reader: ShardReader, kind: str,
                      columns: Sequence[str] | None = None) -> Iterator[dict]:
    """The rows of one kind (``image`` or ``robot_step``) in order, reading the other kind's
    rows not at all (their images are most of the bytes)."""
    for span in reader.row_groups():
        kinds = reader.read_row_group(span.file_index, span.row_group, ["kind"])
        picked = [i for i, k in enumerate(kinds.column("kind").to_pylist()) if k == kind]
        if picked:
            table = reader.read_row_group(span.file_index, span.row_group, columns)
            yield from table.take(picked).to_pylist()


def text_pair(sample: dict) -> tuple[str, str, int] | None:
    """(prompt, response, image index) of a row as a VLM conversation, or None when it has no
    text to learn (a robot step whose target is not visible).

    Image-text rows: the question and the grounding answer on their image. Robot steps: the
    instruction and the localisation reasoning on the annotated camera's image (the box is on
    that camera, so only that image goes with the text).
    """
    if sample["kind"] == "image":
        return sample["prompt"], sample["answer"], 0
    if not sample["reasoning"] or sample["box_camera"] not in sample["cameras"]:
        return None
    return sample["prompt"], sample["reasoning"], sample["cameras"].index(sample["box_camera"])
