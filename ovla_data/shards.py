"""The shard store: a shard set is a directory of Parquet files plus ``manifest.json``.

Writing streams rows to disk in row groups (never accumulate-then-write): each file is written
under a hidden temporary name, fsynced, renamed when complete, and gets a completion marker in
``_markers/``; the manifest (row counts and sha256 per file) is written last, atomically. A
directory without a manifest is an unfinished run, never a valid set. Readers iterate record
batches with column projection or fetch rows by global index, reading one row group at a time.
"""

from __future__ import annotations

import bisect
import hashlib
import json
import os
import shlex
import sys
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from ovla_data import __version__
from ovla_data.errors import IncompleteShardSetError, SchemaMismatchError, ShardSetError
from ovla_data.records import (
    ROW_KINDS,
    CreatedBy,
    ParentRef,
    QuarantineEntry,
    Record,
    ShardFile,
    ShardSetManifest,
    arrow_schema,
    row_model,
    schema_fingerprint,
)

MANIFEST_NAME = "manifest.json"
MARKERS_DIR = "_markers"
FILE_TEMPLATE = "part-{worker:05d}-{index:05d}.parquet"


def utc_now() -> str:
    """The current time as ISO 8601 UTC with seconds, as records store times."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(directory: Path) -> None:
    """Make a rename or a new file in ``directory`` durable (best effort: some file systems
    cannot fsync a directory)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write a file under a temporary name, fsync it, then rename it into place."""
    tmp = path.with_name(f".{path.name}.tmp")
    mode = "wb" if isinstance(data, bytes) else "w"
    with open(tmp, mode, **({} if isinstance(data, bytes) else {"encoding": "utf-8"})) as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def _payload_bytes(value: Any) -> int:
    """Rough in-memory size of a row, dominated by its binary fields (images, masks)."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return len(value)
    if isinstance(value, str):
        return len(value)
    if isinstance(value, dict):
        return sum(_payload_bytes(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return sum(_payload_bytes(v) for v in value) if value else 0
    return 8


def _leaves(schema) -> Iterator[tuple[str, Any]]:
    """(Parquet path, Arrow type) of every leaf column, e.g. ``images.list.element.bytes``."""
    import pyarrow as pa

    def walk(prefix: str, arrow_type) -> Iterator[tuple[str, Any]]:
        if pa.types.is_struct(arrow_type):
            for i in range(arrow_type.num_fields):
                child = arrow_type.field(i)
                yield from walk(f"{prefix}.{child.name}", child.type)
        elif pa.types.is_list(arrow_type):
            yield from walk(f"{prefix}.list.element", arrow_type.value_type)
        else:
            yield prefix, arrow_type

    for field in schema:
        yield from walk(field.name, field.type)


def leaf_paths(schema) -> list[str]:
    return [path for path, _ in _leaves(schema)]


def binary_leaf_paths(schema) -> set[str]:
    """Columns of encoded media (JPEG, PNG): stored without compression or dictionary, since
    both only cost time on bytes that are already compressed."""
    import pyarrow as pa

    return {path for path, t in _leaves(schema) if pa.types.is_binary(t)}


def _owned(name: str) -> bool:
    """Whether a directory entry is one the shard store writes."""
    return (
        name in (MANIFEST_NAME, MARKERS_DIR, f".{MANIFEST_NAME}.tmp")
        or (name.startswith("part-") and name.endswith(".parquet"))
        or (name.startswith(".part-") and name.endswith(".tmp"))
    )


def check_output(directory: str | Path, *, overwrite: bool = False) -> None:
    """Refuse an output directory that would clobber something, before any work starts.

    An existing complete set needs ``overwrite``; a directory holding files the shard store did
    not write is always refused.
    """
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise ShardSetError(f"{directory} exists and is not a directory")
    if not directory.exists():
        return
    entries = os.listdir(directory)
    foreign = sorted(e for e in entries if not _owned(e))
    if foreign:
        raise ShardSetError(
            f"{directory} is not empty and is not a shard set (found {foreign[0]!r}): "
            "choose a new or empty output directory"
        )
    if MANIFEST_NAME in entries and not overwrite:
        raise ShardSetError(
            f"{directory} already holds a shard set: pass --overwrite to replace it, "
            "or choose another output directory"
        )


def prepare_output(directory: Path, *, overwrite: bool = False, resume: bool = False) -> None:
    """Make ``directory`` ready for a new shard set (see ``check_output`` for what is refused).

    With ``resume`` the completed files of an unfinished run are kept.
    """
    directory = Path(directory)
    check_output(directory, overwrite=overwrite)
    directory.mkdir(parents=True, exist_ok=True)
    entries = os.listdir(directory)
    complete = MANIFEST_NAME in entries
    keep = set(completed_files(directory)) if resume and not complete else set()
    for entry in entries:
        path = directory / entry
        if entry == MARKERS_DIR:
            for marker in path.iterdir():
                if resume and marker.name.startswith("task-"):
                    continue
                if marker.name.removesuffix(".json") not in keep:
                    marker.unlink()
        elif entry not in keep:
            path.unlink()


def completed_files(directory: Path) -> dict[str, ShardFile]:
    """Files of a (possibly unfinished) run whose completion marker exists, by file name."""
    markers = Path(directory) / MARKERS_DIR
    done: dict[str, ShardFile] = {}
    if not markers.is_dir():
        return done
    for marker in sorted(markers.glob("*.json")):
        try:
            entry = ShardFile.model_validate_json(marker.read_text(encoding="utf-8"))
        except (ValidationError, OSError):
            continue
        if (Path(directory) / entry.path).is_file():
            done[entry.path] = entry
    return done


class ShardWriter:
    """Streams rows of one row model into Parquet files of a shard-set directory.

    Rows are buffered into row groups of ``row_group_rows`` rows (or ``row_group_bytes`` of
    payload), files rotate after ``max_rows_per_file`` rows or ``max_bytes_per_file`` bytes.
    Several writers (one per worker, distinct ``worker`` ids) may write into one directory with
    ``write_manifest=False``; whoever coordinates them then calls ``write_manifest``. Used as a
    context manager, an exception aborts: the file in progress is removed and no manifest is
    written, while completed files keep their markers for a resumed run.

    Examples:
        >>> with ShardWriter(out, CapturedImage, command="capture phone ...") as writer:
        ...     writer.write(row)
    """

    def __init__(
        self,
        directory: str | Path,
        model: type[Record],
        *,
        worker: int = 0,
        max_rows_per_file: int = 50_000,
        max_bytes_per_file: int = 512 * 2**20,
        row_group_rows: int = 128,
        row_group_bytes: int = 32 * 2**20,
        compression: str = "zstd",
        parents: Sequence[ParentRef] = (),
        command: str | None = None,
        info: dict[str, Any] | None = None,
        quarantine: Sequence[QuarantineEntry] = (),
        write_manifest: bool = True,
        overwrite: bool = False,
        prepare: bool = True,
        validate: bool = True,
    ) -> None:
        if model.__name__ not in ROW_KINDS:
            raise ShardSetError(f"{model.__name__} is not a registered row model")
        if max_rows_per_file < 1 or row_group_rows < 1:
            raise ShardSetError("max_rows_per_file and row_group_rows must be at least 1")
        self.directory = Path(directory)
        self.model = model
        self.schema = arrow_schema(model)
        self.worker = worker
        self.max_rows_per_file = max_rows_per_file
        self.max_bytes_per_file = max_bytes_per_file
        self.row_group_rows = row_group_rows
        self.row_group_bytes = row_group_bytes
        self.compression = compression
        self.parents = list(parents)
        self.command = command if command is not None else shlex.join(sys.argv)
        self.info = dict(info or {})
        self.quarantine = list(quarantine)
        self.validate = validate
        self._write_manifest = write_manifest
        if prepare:
            prepare_output(self.directory, overwrite=overwrite)
        else:
            self.directory.mkdir(parents=True, exist_ok=True)
        (self.directory / MARKERS_DIR).mkdir(exist_ok=True)
        self._buffer: list[dict] = []
        self._buffer_bytes = 0
        self._file_index = 0
        self._file_rows = 0
        self._writer = None
        self._sink = None
        self._tmp_path: Path | None = None
        self.files: list[ShardFile] = []
        self.rows_written = 0
        self._closed = False

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def write(self, row: BaseModel | dict) -> None:
        """Add one row (a model instance, or a dict validated against the row model)."""
        if self._closed:
            raise ShardSetError("write() after close()")
        if isinstance(row, BaseModel):
            if type(row) is not self.model:
                raise ShardSetError(
                    f"this writer stores {self.model.__name__} rows, got {type(row).__name__}"
                )
            data = row.model_dump()
        elif self.validate:
            data = self.model.model_validate(row).model_dump()
        else:
            data = row
        self._buffer.append(data)
        self._buffer_bytes += _payload_bytes(data)
        if (
            len(self._buffer) >= self.row_group_rows
            or self._buffer_bytes >= self.row_group_bytes
            or self._file_rows + len(self._buffer) >= self.max_rows_per_file
        ):
            self._flush()

    def write_many(self, rows: Iterable[BaseModel | dict]) -> None:
        for row in rows:
            self.write(row)

    def _open(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        name = FILE_TEMPLATE.format(worker=self.worker, index=self._file_index)
        while (self.directory / name).exists():
            self._file_index += 1
            name = FILE_TEMPLATE.format(worker=self.worker, index=self._file_index)
        self._tmp_path = self.directory / f".{name}.tmp"
        self._sink = pa.OSFile(str(self._tmp_path), "wb")
        media = binary_leaf_paths(self.schema)
        self._writer = pq.ParquetWriter(
            self._sink, self.schema,
            compression={path: "NONE" if path in media else self.compression
                         for path in leaf_paths(self.schema)},
            use_dictionary=[p for p in leaf_paths(self.schema) if p not in media],
        )
        self._file_rows = 0

    def _flush(self) -> None:
        import pyarrow as pa

        if not self._buffer:
            return
        if self._writer is None:
            self._open()
        try:
            table = pa.Table.from_pylist(self._buffer, schema=self.schema)
        except (pa.ArrowInvalid, pa.ArrowTypeError) as err:
            raise ShardSetError(
                f"row does not match the {self.model.__name__} schema: {err}"
            ) from None
        self._writer.write_table(table, row_group_size=len(self._buffer))
        self._file_rows += len(self._buffer)
        self.rows_written += len(self._buffer)
        self._buffer = []
        self._buffer_bytes = 0
        full = self._file_rows >= self.max_rows_per_file
        if full or self._sink.tell() >= self.max_bytes_per_file:
            self._finish_file()

    def _finish_file(self) -> None:
        assert self._writer is not None and self._tmp_path is not None
        self._writer.close()
        self._sink.close()
        _fsync(self._tmp_path)
        final = self.directory / self._tmp_path.name[1:].removesuffix(".tmp")
        entry = ShardFile(
            path=final.name,
            rows=self._file_rows,
            bytes=self._tmp_path.stat().st_size,
            sha256=sha256_file(self._tmp_path),
        )
        self._tmp_path.replace(final)
        write_atomic(self.directory / MARKERS_DIR / f"{final.name}.json", entry.model_dump_json())
        self.files.append(entry)
        self._writer = self._sink = self._tmp_path = None
        self._file_index += 1

    def close(self) -> ShardSetManifest | None:
        """Flush, complete the open file and (unless disabled) write the manifest."""
        if self._closed:
            return None
        self._flush()
        if self._writer is not None:
            self._finish_file()
        if self.rows_written == 0 and not self.files and self._write_manifest:
            self._open()
            self._finish_file()
        self._closed = True
        if not self._write_manifest:
            return None
        return write_manifest(
            self.directory,
            self.model,
            parents=self.parents,
            command=self.command,
            info=self.info,
            quarantine=self.quarantine,
        )

    def abort(self) -> None:
        """Drop the file in progress and write no manifest (completed files stay, for resume)."""
        if self._writer is not None:
            try:
                self._writer.close()
                self._sink.close()
            finally:
                if self._tmp_path is not None:
                    self._tmp_path.unlink(missing_ok=True)
        self._writer = self._sink = self._tmp_path = None
        self._buffer = []
        self._closed = True


def write_manifest(
    directory: str | Path,
    model: type[Record],
    *,
    parents: Sequence[ParentRef] = (),
    command: str | None = None,
    info: dict[str, Any] | None = None,
    quarantine: Sequence[QuarantineEntry] = (),
) -> ShardSetManifest:
    """Write ``manifest.json`` from the completion markers in ``directory`` (atomically)."""
    directory = Path(directory)
    files = sorted(completed_files(directory).values(), key=lambda f: f.path)
    manifest = ShardSetManifest(
        kind=ROW_KINDS[model.__name__],
        row_model=model.__name__,
        schema_fingerprint=schema_fingerprint(arrow_schema(model)),
        num_rows=sum(f.rows for f in files),
        files=files,
        parents=list(parents),
        created_by=CreatedBy(
            version=__version__,
            command=command if command is not None else shlex.join(sys.argv),
            created_at=utc_now(),
        ),
        quarantine=list(quarantine),
        info=dict(info or {}),
    )
    write_atomic(directory / MANIFEST_NAME, manifest.model_dump_json(indent=2) + "\n")
    return manifest


def read_manifest(directory: str | Path) -> ShardSetManifest:
    """Load and check a shard set's manifest; every problem is a one-line ShardSetError."""
    directory = Path(directory)
    if not directory.exists():
        raise ShardSetError(f"{directory}: no such shard set")
    if not directory.is_dir():
        raise ShardSetError(f"{directory} is a file, not a shard-set directory")
    path = directory / MANIFEST_NAME
    if not path.is_file():
        if any(_owned(e) for e in os.listdir(directory)):
            raise IncompleteShardSetError(
                f"{directory} has no {MANIFEST_NAME}: the run that wrote it did not finish; "
                "run it again"
            )
        raise ShardSetError(f"{directory} is not a shard set (no {MANIFEST_NAME})")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ShardSetError(f"{path} is not valid JSON: {err}") from None
    try:
        return ShardSetManifest.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "manifest"
        raise ShardSetError(f"{path}: {where}: {first['msg']}") from None


@dataclass(frozen=True)
class RowGroupSpan:
    """Where a row group lies: file index, row group index, first global row, row count."""

    file_index: int
    row_group: int
    start: int
    rows: int


class ShardReader:
    """Reads a shard set: record batches with column projection, rows, or rows by index.

    Random access reads only the row group that holds the row (and keeps the last one), so
    a sampler that walks a shuffled order touches each row group's bytes, not whole files.
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.manifest = read_manifest(self.directory)
        self.model = row_model(self.manifest.row_model)
        self.schema = arrow_schema(self.model)
        expected = schema_fingerprint(self.schema)
        if self.manifest.schema_fingerprint != expected:
            raise SchemaMismatchError(
                f"{self.directory} was written with another {self.manifest.row_model} schema "
                f"(fingerprint {self.manifest.schema_fingerprint}, this version expects "
                f"{expected}): rewrite it with this version of ovla-data"
            )
        self._offsets = [0]
        for f in self.manifest.files:
            self._offsets.append(self._offsets[-1] + f.rows)
        self._files: dict[int, Any] = {}
        self._group_starts: dict[int, list[int]] = {}
        self._cached: tuple[tuple, Any] | None = None

    def __len__(self) -> int:
        return self.manifest.num_rows

    @property
    def kind(self) -> str:
        return self.manifest.kind

    @property
    def paths(self) -> list[Path]:
        return [self.directory / f.path for f in self.manifest.files]

    def manifest_sha256(self) -> str:
        return sha256_file(self.directory / MANIFEST_NAME)

    def as_parent(self) -> ParentRef:
        """This set as the parent of a set made from it (for lineage in the new manifest)."""
        return ParentRef(
            path=str(self.directory.resolve()),
            manifest_sha256=self.manifest_sha256(),
            kind=self.manifest.kind,
        )

    def _file(self, index: int):
        import pyarrow.parquet as pq

        if index not in self._files:
            path = self.paths[index]
            try:
                self._files[index] = pq.ParquetFile(path)
            except FileNotFoundError:
                raise ShardSetError(f"{path} is listed in the manifest but missing") from None
            except OSError as err:
                raise ShardSetError(f"{path} cannot be read as Parquet: {err}") from None
        return self._files[index]

    def _row_group_starts(self, index: int) -> list[int]:
        if index not in self._group_starts:
            meta = self._file(index).metadata
            starts = [0]
            for g in range(meta.num_row_groups):
                starts.append(starts[-1] + meta.row_group(g).num_rows)
            self._group_starts[index] = starts
        return self._group_starts[index]

    def row_groups(self) -> list[RowGroupSpan]:
        """Every row group of the set in order, with its global row range."""
        spans = []
        for i in range(len(self.manifest.files)):
            starts = self._row_group_starts(i)
            for g in range(len(starts) - 1):
                spans.append(RowGroupSpan(i, g, self._offsets[i] + starts[g],
                                          starts[g + 1] - starts[g]))
        return spans

    def read_row_group(self, file_index: int, row_group: int,
                       columns: Sequence[str] | None = None):
        """One row group as a ``pyarrow.Table`` (cached while the same group is asked again)."""
        key = (file_index, row_group, tuple(columns) if columns is not None else None)
        if self._cached is not None and self._cached[0] == key:
            return self._cached[1]
        table = self._file(file_index).read_row_group(
            row_group, columns=list(columns) if columns is not None else None
        )
        self._cached = (key, table)
        return table

    def iter_batches(self, columns: Sequence[str] | None = None,
                     batch_size: int = 1024) -> Iterator[Any]:
        """Record batches in order over every file, reading only ``columns``."""
        cols = list(columns) if columns is not None else None
        for i in range(len(self.manifest.files)):
            yield from self._file(i).iter_batches(batch_size=batch_size, columns=cols)

    def iter_rows(self, columns: Sequence[str] | None = None) -> Iterator[dict]:
        """Rows as plain dicts, in order."""
        for batch in self.iter_batches(columns):
            yield from batch.to_pylist()

    def iter_records(self) -> Iterator[Record]:
        """Rows as validated row-model instances, in order."""
        for row in self.iter_rows():
            yield self.model.model_validate(row)

    def locate(self, index: int) -> tuple[int, int, int]:
        """(file index, row group, row within the group) of a global row index."""
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"row {index} out of range for a shard set of {n} rows")
        index %= n
        f = bisect.bisect_right(self._offsets, index) - 1
        local = index - self._offsets[f]
        starts = self._row_group_starts(f)
        g = bisect.bisect_right(starts, local) - 1
        return f, g, local - starts[g]

    def row(self, index: int, columns: Sequence[str] | None = None) -> dict:
        """One row by global index (negative counts from the end), as a dict."""
        f, g, r = self.locate(index)
        return self.read_row_group(f, g, columns).slice(r, 1).to_pylist()[0]

    def __getitem__(self, index: int) -> dict:
        return self.row(index)

    def __iter__(self) -> Iterator[dict]:
        return self.iter_rows()
