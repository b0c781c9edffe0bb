"""Checks a shard set end to end: manifest, checksums, schema, row counts, rows and boxes.

``validate_shard_set`` never raises on a bad set: it returns every problem with where it is
(file, row, sample id), so the CLI can list them and exit non-zero.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import ValidationError

from ovla_data.errors import ShardSetError
from ovla_data.records import schema_fingerprint
from ovla_data.shards import MANIFEST_NAME, MARKERS_DIR, ShardReader, sha256_file

MAX_ROW_PROBLEMS = 50


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a shard set, and where: a file, ``file:row`` or the manifest."""

    where: str
    what: str

    def __str__(self) -> str:
        return f"{self.where}: {self.what}"


@dataclass
class ValidationReport:
    directory: Path
    num_rows: int = 0
    files_checked: int = 0
    rows_checked: int = 0
    boxes_checked: int = 0
    problems: list[Problem] = field(default_factory=list)
    suppressed: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems


def _check_files(reader: ShardReader, report: ValidationReport) -> list[int]:
    """Checksums, sizes, Parquet footers, schemas and row counts; returns the readable files."""
    import pyarrow.parquet as pq

    readable = []
    fingerprint = reader.manifest.schema_fingerprint
    for i, entry in enumerate(reader.manifest.files):
        path = reader.directory / entry.path
        report.files_checked += 1
        if not path.is_file():
            report.problems.append(Problem(entry.path, "listed in the manifest but missing"))
            continue
        size = path.stat().st_size
        if size != entry.bytes:
            report.problems.append(
                Problem(entry.path, f"size is {size} bytes, the manifest says {entry.bytes} "
                                    "(truncated or rewritten)"))
        digest = sha256_file(path)
        if digest != entry.sha256:
            report.problems.append(
                Problem(entry.path, f"sha256 {digest[:16]}… differs from the manifest's "
                                    f"{entry.sha256[:16]}… (the file changed after writing)"))
        try:
            meta = pq.ParquetFile(path).metadata
            schema = pq.read_schema(path)
        except Exception as err:  # pyarrow raises several types for corrupt footers
            report.problems.append(Problem(entry.path, f"not readable as Parquet: {err}"))
            continue
        if schema_fingerprint(schema) != fingerprint:
            report.problems.append(
                Problem(entry.path, f"schema fingerprint {schema_fingerprint(schema)} differs "
                                    f"from the manifest's {fingerprint}"))
            continue
        if meta.num_rows != entry.rows:
            report.problems.append(
                Problem(entry.path, f"holds {meta.num_rows} rows, the manifest says "
                                    f"{entry.rows}"))
        readable.append(i)
    total = sum(f.rows for f in reader.manifest.files)
    if total != reader.manifest.num_rows:
        report.problems.append(
            Problem(MANIFEST_NAME, f"num_rows is {reader.manifest.num_rows} but its files "
                                   f"hold {total}"))
    return readable


def _check_strays(reader: ShardReader, report: ValidationReport) -> None:
    listed = {f.path for f in reader.manifest.files}
    for name in sorted(os.listdir(reader.directory)):
        if name in (MANIFEST_NAME, MARKERS_DIR) or name in listed:
            continue
        if name.endswith(".parquet"):
            report.problems.append(Problem(name, "Parquet file not listed in the manifest"))
        elif name.endswith(".tmp"):
            report.problems.append(Problem(name, "leftover temporary file of an unfinished "
                                                 "write"))


def _iter_file_rows(reader: ShardReader, file_index: int) -> Iterator[tuple[int, dict]]:
    local = 0
    for batch in reader._file(file_index).iter_batches(batch_size=256):
        for row in batch.to_pylist():
            yield local, row
            local += 1


def _check_rows(reader: ShardReader, readable: list[int], report: ValidationReport) -> None:
    from ovla_data.boxes import xyxy_problems

    seen: dict[str, str] = {}
    row_problems = 0

    def add(problem: Problem) -> None:
        nonlocal row_problems
        row_problems += 1
        if row_problems <= MAX_ROW_PROBLEMS:
            report.problems.append(problem)
        else:
            report.suppressed += 1

    for i in readable:
        name = reader.manifest.files[i].path
        try:
            rows = list(_iter_file_rows(reader, i))
        except Exception as err:
            add(Problem(name, f"rows cannot be decoded: {err}"))
            continue
        for local, row in rows:
            report.rows_checked += 1
            sample_id = row.get("sample_id", "?")
            where = f"{name}:{local} (sample {sample_id})"
            if sample_id in seen:
                add(Problem(where, f"duplicate sample_id, first at {seen[sample_id]}"))
            else:
                seen[sample_id] = f"{name}:{local}"
            try:
                record = reader.model.model_validate(row)
            except ValidationError as err:
                first = err.errors()[0]
                loc = ".".join(str(p) for p in first["loc"])
                add(Problem(where, f"{loc}: {first['msg']}"))
                continue
            for label, box, width, height in record.iter_boxes():
                report.boxes_checked += 1
                (problem,) = xyxy_problems([box.xyxy()], width, height)
                if problem is not None:
                    add(Problem(where, f"{label} {list(box.xyxy())}: {problem}"))


def validate_shard_set(directory: str | Path, *, check_rows: bool = True) -> ValidationReport:
    """Every problem of the shard set at ``directory`` (an empty list means it is sound)."""
    report = ValidationReport(directory=Path(directory))
    try:
        reader = ShardReader(directory)
    except ShardSetError as err:
        report.problems.append(Problem(str(directory), str(err)))
        return report
    report.num_rows = reader.manifest.num_rows
    readable = _check_files(reader, report)
    _check_strays(reader, report)
    if check_rows:
        _check_rows(reader, readable, report)
    return report
