"""The sources of a mixture: checked before any work starts, then read row group by row group.

``scan_source`` reads only the small columns of a shard set (status, object, box, sizes, episode)
and decides which rows are usable, checking everything that could otherwise fail mid-run: the
set exists and holds annotated rows, it has usable rows, the template exists, every object name
is one the template accepts and every box it will render is a valid box on its image. The
result, a ``SourcePlan``, is small and picklable (NumPy arrays of row numbers), so DataLoader
workers and engine processes get it without rescanning.

``SourceReader`` fetches usable rows by number with the columns a mixed sample needs, reading
whole row groups (kept in a small LRU cache) and converting only the rows asked for.
``build_samples`` turns fetched rows into ``MixedSample`` dicts with the rendered text.
"""

from __future__ import annotations

import json
from collections import Counter, OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ovla_data.boxes import EDGE_TOLERANCE_PX, xyxy_problems
from ovla_data.errors import OvlaError
from ovla_data.mix.sequence import WINDOW_GROUPS
from ovla_data.mix.spec import (
    DEFAULT_IMAGE_STATUSES,
    DEFAULT_ROBOT_STATUSES,
    SHUFFLE_BYTES,
    SHUFFLE_ROWS,
    MixSpecError,
    MixtureSpec,
    SourceSpec,
)
from ovla_data.records import ParentRef

__all__ = [
    "IMAGE_COLUMNS",
    "ROBOT_COLUMNS",
    "SourcePlan",
    "SourceReader",
    "build_samples",
    "render_answer",
    "scan_source",
]

IMAGE_COLUMNS = ("sample_id", "object", "camera", "image", "width", "height", "box")
"""Columns of an ``AnnotatedImage`` set that a mixed sample is made from."""

ROBOT_COLUMNS = ("sample_id", "dataset", "episode_id", "frame_index", "timestamp", "instruction",
                 "object", "state", "action", "cameras", "images", "widths", "heights",
                 "annotated_camera", "box", "box_origin", "status")
"""Columns of an ``AnnotatedRobotStep`` set that a mixed sample is made from."""

_KINDS = {"AnnotatedImage": "image", "AnnotatedRobotStep": "robot_step"}
_BOX_KEYS = ("x1", "y1", "x2", "y2")


@dataclass
class SourcePlan:
    """What a scan found: the usable rows of one source and how to render them."""

    name: str
    index: int
    kind: str  # "image" or "robot_step"
    path: str
    template: str
    weight: float
    weight_by: str
    paraphrase: bool
    include_status: tuple[str, ...]
    total_rows: int
    row_index: np.ndarray | None  # usable rows' global indices, ascending (None: every row)
    usable: int
    group_starts: np.ndarray  # first global row of each row group of the set, plus the end
    group_locations: np.ndarray  # (file index, row group) of each row group, shape (G, 2)
    group_sizes: np.ndarray  # usable rows per row group
    episodes: np.ndarray | None  # episode number of each usable row (weight_by="episode")
    names: dict[str, str]  # object name as stored -> as rendered (checked, stripped)
    statuses: dict[str, int]
    excluded: dict[str, int]
    empty_reasoning: int
    manifest_sha256: str
    parent: ParentRef
    shuffle_block: int
    info: dict[str, Any] = field(default_factory=dict)

    def global_rows(self, usable: np.ndarray) -> np.ndarray:
        """The set's row index of each usable-row number."""
        usable = np.asarray(usable, dtype=np.int64)
        return usable if self.row_index is None else self.row_index[usable].astype(np.int64)

    @property
    def unit(self) -> str:
        """What one sample of this source is: an image-text pair or a robot frame."""
        return "image" if self.kind == "image" else "frame"


def _column(table, name: str) -> np.ndarray:
    return table.column(name).to_numpy(zero_copy_only=False)


def _box_arrays(table) -> tuple[np.ndarray, np.ndarray]:
    """(present mask, (N, 4) float coordinates with NaN where absent) of the ``box`` column."""
    import pyarrow.compute as pc

    column = table.column("box").combine_chunks()
    present = column.is_valid().to_numpy(zero_copy_only=False)
    coords = np.stack([pc.struct_field(column, key).to_numpy(zero_copy_only=False)
                       .astype(np.float64) for key in _BOX_KEYS], axis=1) \
        if len(column) else np.empty((0, 4))
    coords[~present] = np.nan
    return present, coords


def _annotated_sizes(table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(width, height, found) of each robot row's annotated camera, vectorised over lists."""
    n = len(table)
    cams = table.column("cameras").combine_chunks()
    offsets = cams.offsets.to_numpy()
    counts = np.diff(offsets)
    flat = cams.flatten().to_numpy(zero_copy_only=False)
    annotated = _column(table, "annotated_camera")
    match = np.equal(flat, np.repeat(annotated, counts))
    row_of = np.repeat(np.arange(n), counts)
    first = np.full(n, -1, dtype=np.int64)
    hits = np.flatnonzero(match)[::-1]  # assigned last-to-first: the first match wins
    first[row_of[hits]] = hits - offsets[:-1][row_of[hits]]
    found = first >= 0
    out = []
    for name in ("widths", "heights"):
        column = table.column(name).combine_chunks()
        starts = column.offsets.to_numpy()[:-1] - column.offsets.to_numpy()[0]
        values = column.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
        picked = np.full(n, np.nan)
        picked[found] = values[starts[found] + first[found]]
        out.append(picked)
    return out[0], out[1], found


def _bad_boxes(coords: np.ndarray, widths: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """Which rows' boxes are not valid pixel xyxy boxes on their image (as ``boxes`` checks)."""
    x1, y1, x2, y2 = coords.T
    t = EDGE_TOLERANCE_PX
    with np.errstate(invalid="ignore"):
        good = (np.isfinite(coords).all(axis=1) & (x1 < x2) & (y1 < y2)
                & (np.minimum(x1, y1) >= -t) & (x2 <= widths + t) & (y2 <= heights + t))
    return ~good


def _open_parquet(path):
    import pyarrow.parquet as pq

    from ovla_data.errors import ShardSetError

    try:
        # without pre-buffering: a pre-buffered file keeps its last row group's raw bytes
        return pq.ParquetFile(path, pre_buffer=False)
    except FileNotFoundError:
        raise ShardSetError(f"{path} is listed in the manifest but missing") from None
    except OSError as err:
        raise ShardSetError(f"{path} cannot be read as Parquet: {err}") from None


def _row_groups(reader) -> list:
    """The set's row groups (as ``ShardReader.row_groups``), reading one footer at a time."""
    from ovla_data.shards import RowGroupSpan

    spans, start = [], 0
    for i, path in enumerate(reader.paths):
        meta = _open_parquet(path).metadata
        for g in range(meta.num_row_groups):
            rows = meta.row_group(g).num_rows
            spans.append(RowGroupSpan(i, g, start, rows))
            start += rows
    if start != len(reader):
        from ovla_data.errors import ShardSetError

        raise ShardSetError(f"{reader.directory}: its files hold {start} rows, the manifest "
                            f"says {len(reader)}; check it with ovla-data validate")
    return spans


def default_shuffle_block(reader) -> int:
    """Rows in about ``SHUFFLE_BYTES`` of a set's stored rows (bounded by ``SHUFFLE_ROWS``)."""
    row_bytes = sum(f.bytes for f in reader.manifest.files) / max(1, len(reader))
    low, high = SHUFFLE_ROWS
    return int(min(high, max(low, SHUFFLE_BYTES // max(1.0, row_bytes))))


def _source_error(source: SourceSpec, message: str) -> MixSpecError:
    return MixSpecError(f"source {source.name!r} ({source.path}): {message}")


def scan_source(source: SourceSpec, index: int, spec: MixtureSpec) -> SourcePlan:
    """Check one source and find its usable rows (one-line ``MixSpecError`` on any problem)."""
    from ovla_data.shards import ShardReader
    from ovla_data.templates import check_object_name, get_template

    template = spec.grounding_template()
    try:
        get_template(template)
    except OvlaError as err:
        raise _source_error(source, str(err)) from None
    try:
        reader = ShardReader(source.path)
    except OvlaError as err:
        raise MixSpecError(f"source {source.name!r}: {err}") from None
    row_model = reader.manifest.row_model
    kind = _KINDS.get(row_model)
    if kind is None:
        raise _source_error(
            source, f"holds {row_model} rows; mix reads annotated or reviewed sets "
                    "(AnnotatedImage, AnnotatedRobotStep): run ovla-data annotate first")
    if source.weight_by == "episode" and kind != "robot_step":
        raise _source_error(source, "weight_by = 'episode' is for robot sources; this set "
                                    "holds image-text pairs")
    statuses = tuple(source.include_status or (DEFAULT_IMAGE_STATUSES if kind == "image"
                                               else DEFAULT_ROBOT_STATUSES))
    if kind == "image":
        columns = ["status", "object", "box", "width", "height"]
    else:
        columns = ["status", "object", "box", "box_origin", "annotated_camera", "cameras",
                   "widths", "heights", "dataset", "episode_id"]
    spans = _row_groups(reader)
    status_counts: Counter[str] = Counter()
    excluded: Counter[str] = Counter()
    rows_parts: list[np.ndarray] = []
    sizes: list[np.ndarray] = []
    names: dict[str, str] = {}
    episode_ids: dict[str, int] = {}
    episodes: list[np.ndarray] = []
    empty = 0
    for file_index, path in enumerate(reader.paths):  # one footer at a time
        file_spans = [sp for sp in spans if sp.file_index == file_index]
        if not file_spans:
            continue
        table = _open_parquet(path).read(columns=columns).combine_chunks()
        first_row = file_spans[0].start
        status = _column(table, "status").astype(str)
        values, counts = np.unique(status, return_counts=True)
        status_counts.update(dict(zip(values.tolist(), counts.tolist(), strict=True)))
        keep = np.isin(status, statuses)
        excluded["status"] += int((~keep).sum())
        present, coords = _box_arrays(table)
        objects = _column(table, "object")
        if kind == "image":
            no_box = keep & ~present
            excluded["no_box"] += int(no_box.sum())
            keep &= present
            widths = _column(table, "width").astype(np.float64)
            heights = _column(table, "height").astype(np.float64)
            render = keep.copy()
        else:
            origin = _column(table, "box_origin")
            hidden = (origin == "none") | (status == "not_visible") | ~present
            render = keep & ~hidden
            no_object = render & np.equal(objects, None)
            excluded["box_without_object"] += int(no_object.sum())
            keep &= ~no_object
            render &= ~no_object
            empty += int((keep & hidden).sum())
            widths, heights, found = _annotated_sizes(table)
            lost = render & ~found
            if lost.any():
                i = int(np.flatnonzero(lost)[0])
                raise _source_error(source, f"row {first_row + i} has a box but its annotated "
                                            "camera is not one of its cameras")
        bad = render & _bad_boxes(coords, widths, heights)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            (problem,) = xyxy_problems(coords[i], widths[i], heights[i])
            raise _source_error(
                source, f"row {first_row + i} has box {coords[i].tolist()} on its "
                        f"{widths[i]:g}x{heights[i]:g} image: {problem}; check the set with "
                        "ovla-data validate")
        rendered = objects[render]
        for raw in dict.fromkeys(rendered.tolist()):
            if raw not in names:
                try:
                    names[raw] = check_object_name(raw)
                except OvlaError as err:
                    i = int(np.flatnonzero(render & np.equal(objects, raw))[0])
                    raise _source_error(source, f"row {first_row + i}: {err}") from None
        local = np.flatnonzero(keep)
        rows_parts.append(first_row + local)
        bounds = np.array([sp.start - first_row for sp in file_spans], dtype=np.int64)
        sizes.append(np.add.reduceat(keep.astype(np.int64), bounds)
                     if len(keep) else np.zeros(len(bounds), dtype=np.int64))
        if kind == "robot_step":
            import pyarrow.compute as pc

            keys = pc.binary_join_element_wise(table.column("dataset"),
                                               table.column("episode_id"), "/")
            encoded = keys.combine_chunks().dictionary_encode()
            mapping = np.array([episode_ids.setdefault(k, len(episode_ids))
                                for k in encoded.dictionary.to_pylist()], dtype=np.int64)
            codes = encoded.indices.to_numpy(zero_copy_only=False).astype(np.int64)
            episodes.append(mapping[codes[local]] if len(mapping) else codes[local])
    rows = np.concatenate(rows_parts) if rows_parts else np.empty(0, dtype=np.int64)
    if len(rows) == 0:
        counts = ", ".join(f"{k} {v}" for k, v in sorted(status_counts.items())) or "none"
        raise _source_error(
            source, f"no usable rows: {len(reader)} rows (statuses: {counts}), include_status "
                    f"is {list(statuses)}")
    group_starts = np.array([s.start for s in spans] + [len(reader)], dtype=np.int64)
    locations = np.array([(s.file_index, s.row_group) for s in spans], dtype=np.int64) \
        .reshape(-1, 2)
    return SourcePlan(
        name=source.name, index=index, kind=kind, path=str(source.path), template=template,
        weight=source.weight, weight_by=source.weight_by, paraphrase=source.paraphrase,
        include_status=statuses, total_rows=len(reader),
        row_index=None if len(rows) == len(reader) else _compact(rows), usable=len(rows),
        group_starts=group_starts, group_locations=locations,
        group_sizes=np.concatenate(sizes) if sizes else np.empty(0, dtype=np.int64),
        episodes=_compact(np.concatenate(episodes)) if source.weight_by == "episode" else None,
        names=names, statuses=dict(sorted(status_counts.items())),
        excluded={k: v for k, v in sorted(excluded.items()) if v},
        empty_reasoning=empty, manifest_sha256=reader.manifest_sha256(),
        parent=reader.as_parent(),
        shuffle_block=spec.shuffle_block or default_shuffle_block(reader),
        info={"episodes": len(episode_ids)} if kind == "robot_step" else {},
    )


def _compact(values: np.ndarray) -> np.ndarray:
    """Row numbers as int32 where they fit (plans travel to every worker)."""
    return values.astype(np.int32 if len(values) == 0 or values.max() < 2**31 else np.int64)


class _Group:
    """A cached row group: the small columns as a table, the images as one data buffer with
    offsets, so an image is copied straight out of it into ``bytes`` (once, and never into
    an intermediate Arrow array)."""

    __slots__ = ("small", "data", "starts", "paths", "offsets", "rows")

    def __init__(self, table, image_column: str, many: bool) -> None:
        self.rows = table.num_rows
        self.small = table.drop_columns([image_column])
        column = table.column(image_column)
        images = column.chunk(0) if column.num_chunks == 1 else column.combine_chunks()
        if many:  # list<struct<bytes, path>>: one entry per camera
            offsets = images.offsets.to_numpy()
            self.offsets = offsets - offsets[0]
            images = images.values.slice(int(offsets[0]), int(offsets[-1] - offsets[0]))
        else:
            self.offsets = None
        column = images.field("bytes")
        _, value_offsets, data = column.buffers()[:3]
        import pyarrow as pa

        wide = pa.types.is_large_binary(column.type)
        starts = np.frombuffer(value_offsets, dtype=np.int64 if wide else np.int32)
        self.starts = starts[column.offset:column.offset + len(column) + 1].tolist()
        self.data = data
        self.paths = images.field("path").to_pylist()

    def images(self, local: int) -> list[dict]:
        span = (range(self.offsets[local], self.offsets[local + 1])
                if self.offsets is not None else (local,))
        starts, data, paths = self.starts, self.data, self.paths
        return [{"bytes": data.slice(starts[k], starts[k + 1] - starts[k]).to_pybytes(),
                 "path": paths[k]} for k in span]


class SourceReader:
    """Fetches usable rows of one source by number, one row group read at a time.

    Row groups read stay in an LRU cache of at most ``cache_rows`` rows (at least one group),
    so the rows of one shuffle block are read from disk once. Only the rows asked for are
    converted to Python, and image bytes are copied once, straight into ``bytes``: samples
    hold no views that would keep an evicted row group alive.
    """

    def __init__(self, plan: SourcePlan, *, cache_rows: int = 4096,
                 footer_groups: int | None = None) -> None:
        self.plan = plan
        if footer_groups is None:  # two windows of files, each window one file over
            largest = int(np.bincount(plan.group_locations[:, 0]).max()) \
                if len(plan.group_locations) else 1
            footer_groups = 2 * (WINDOW_GROUPS + largest)
        self.footer_groups = footer_groups
        self._files: OrderedDict[int, Any] = OrderedDict()
        self._file_groups = 0
        self.columns = list(IMAGE_COLUMNS if plan.kind == "image" else ROBOT_COLUMNS)
        self.image_column = "image" if plan.kind == "image" else "images"
        self.cache_rows = max(1, cache_rows)
        self._reader = None
        self._groups: OrderedDict[int, _Group] = OrderedDict()
        self._cached_rows = 0

    def _file(self, index: int):
        """An open Parquet file, from an LRU of files holding at most ``footer_groups`` row
        groups (a footer's memory grows with its row groups)."""
        pf = self._files.get(index)
        if pf is not None:
            self._files.move_to_end(index)
            return pf
        pf = _open_parquet(self._reader.paths[index])
        self._files[index] = pf
        self._file_groups += pf.metadata.num_row_groups
        while len(self._files) > 1 and self._file_groups > self.footer_groups:
            _, old = self._files.popitem(last=False)
            self._file_groups -= old.metadata.num_row_groups
        return pf

    def _group(self, group: int) -> _Group:
        cached = self._groups.get(group)
        if cached is not None:
            self._groups.move_to_end(group)
            return cached
        if self._reader is None:
            from ovla_data.shards import ShardReader

            self._reader = ShardReader(self.plan.path)
            if self._reader.manifest_sha256() != self.plan.manifest_sha256:
                raise MixSpecError(f"source {self.plan.name!r} ({self.plan.path}) changed "
                                   "since the mixture was planned: plan it again")
        f, g = (int(v) for v in self.plan.group_locations[group])
        table = self._file(f).read_row_group(g, columns=self.columns)
        cached = _Group(table, self.image_column, many=self.plan.kind == "robot_step")
        self._groups[group] = cached
        self._cached_rows += cached.rows
        while len(self._groups) > 1 and self._cached_rows > self.cache_rows:
            _, old = self._groups.popitem(last=False)
            self._cached_rows -= old.rows
        return cached

    def fetch(self, usable: np.ndarray) -> list[dict]:
        """The rows (dicts of ``columns``) of the given usable-row numbers, in that order."""
        rows = self.plan.global_rows(usable)
        groups = np.searchsorted(self.plan.group_starts, rows, side="right") - 1
        local = rows - self.plan.group_starts[groups]
        out: list[dict | None] = [None] * len(rows)
        # visit groups in order of first use, so a cache smaller than a block still works
        _, first = np.unique(groups, return_index=True)
        many = self.plan.kind == "robot_step"
        for g in groups[np.sort(first)]:
            pick = np.flatnonzero(groups == g)
            cached = self._group(int(g))
            locals_ = local[pick]
            small = cached.small.take(locals_).to_pylist()
            for i, at, row in zip(pick.tolist(), locals_.tolist(), small, strict=True):
                images = cached.images(at)
                row[self.image_column] = images if many else images[0]
                out[i] = row
        return out  # type: ignore[return-value]

    def close(self) -> None:
        self._groups.clear()
        self._files.clear()
        self._cached_rows = self._file_groups = 0
        self._reader = None


def render_answer(template, name: str, q: Sequence[int]) -> str:
    """The grounding string of one box already quantised to the template's units ``q``.

    The same text as ``templates.render_grounding`` (a test checks it for every template),
    without re-validating the name and box that the source scan checked.
    """
    row = dict(zip(_BOX_KEYS, (int(v) for v in q), strict=True))
    if template.layout == "json":
        item = {template.box_key: [row[k] for k in _BOX_KEYS], template.label_key: name}
        return json.dumps([item], ensure_ascii=template.ensure_ascii)
    return template.answer.format(object=name, boxes=template.box.format(object=name, **row))


def _quantise(template, boxes: list[dict], widths: list[int], heights: list[int]) -> list:
    """Template units of each box, computed per distinct image size (vectorised)."""
    from ovla_data.templates import quantize_boxes

    out: list = [None] * len(boxes)
    by_size: dict[tuple[int, int], list[int]] = {}
    for i, (w, h) in enumerate(zip(widths, heights, strict=True)):
        by_size.setdefault((w, h), []).append(i)
    for (w, h), idx in by_size.items():
        arr = np.array([[boxes[i][k] for k in _BOX_KEYS] for i in idx], dtype=np.float64)
        q = quantize_boxes(template, arr, w, h).tolist()
        for i, qi in zip(idx, q, strict=True):
            out[i] = qi
    return out


class _Text:
    """Cached per-process rendering helpers (templates, questions)."""

    def __init__(self, plan: SourcePlan, seed: int) -> None:
        from ovla_data.templates import get_template

        self.template = get_template(plan.template)
        self.questions: dict[str, str] = {}
        self.seed = seed

    def question(self, plan: SourcePlan, name: str, sample_id: str, repeat: int) -> str:
        from ovla_data.templates import render_question

        if plan.paraphrase:
            return render_question(name, seed=f"{self.seed}:{sample_id}:{repeat}",
                                   paraphrase=True)
        text = self.questions.get(name)
        if text is None:
            text = self.questions[name] = render_question(name)
        return text


def _sample_ids(source: str, sample_ids: list[str], repeats: Sequence[int]) -> list[str]:
    """``make_sample_id("mix", source, sample_id, str(repeat))`` of each row, sharing the
    hash of the common prefix."""
    import hashlib

    prefix = hashlib.sha256()
    for part in (b"mix", source.encode("utf-8")):
        prefix.update(len(part).to_bytes(8, "little"))
        prefix.update(part)
    out = []
    for sid, rep in zip(sample_ids, repeats, strict=True):
        digest = prefix.copy()
        for part in (sid.encode("utf-8"), str(rep).encode()):
            digest.update(len(part).to_bytes(8, "little"))
            digest.update(part)
        out.append(digest.hexdigest()[:20])
    return out


def build_samples(plan: SourcePlan, text: _Text, rows: list[dict], positions: Sequence[int],
                  usable: Sequence[int], repeats: Sequence[int]) -> list[dict]:
    """``MixedSample`` dicts (images as ``{"bytes", "path"}``) for fetched rows."""
    out = []
    rows_of = plan.global_rows(np.asarray(usable, dtype=np.int64)).tolist()
    ids = _sample_ids(plan.name, [r["sample_id"] for r in rows], repeats)
    name_of = plan.names
    source = plan.name
    template_name = plan.template
    if plan.kind == "image":
        q = _quantise(text.template, [r["box"] for r in rows], [r["width"] for r in rows],
                      [r["height"] for r in rows])
        for i, (row, qi, pos, rep, mid) in enumerate(zip(rows, q, positions, repeats, ids,
                                                         strict=True)):
            name = name_of[row["object"]]
            sid = row["sample_id"]
            camera = row["camera"] or "image"
            out.append({
                "sample_id": mid,
                "index": int(pos), "source": source, "kind": "image",
                "source_sample_id": sid, "source_row": int(rows_of[i]), "repeat": int(rep),
                "template": template_name, "object": name,
                "prompt": text.question(plan, name, sid, int(rep)),
                "answer": render_answer(text.template, name, qi), "reasoning": None,
                "cameras": [camera], "images": [row["image"]],
                "widths": [row["width"]], "heights": [row["height"]],
                "box": row["box"], "box_camera": camera,
                "dataset": None, "episode_id": None, "frame_index": None, "timestamp": None,
                "state": [], "action": [], "box_origin": None,
            })
        return out
    render = []
    for row in rows:
        box = row["box"]
        hidden = (box is None or row["box_origin"] == "none" or row["status"] == "not_visible")
        render.append(not hidden)
    picked = [i for i, r in enumerate(render) if r]
    sizes_w, sizes_h = [], []
    for i in picked:
        row = rows[i]
        j = row["cameras"].index(row["annotated_camera"])
        sizes_w.append(row["widths"][j])
        sizes_h.append(row["heights"][j])
    q = _quantise(text.template, [rows[i]["box"] for i in picked], sizes_w, sizes_h)
    quantised = dict(zip(picked, q, strict=True))
    for i, (row, pos, rep, mid) in enumerate(zip(rows, positions, repeats, ids, strict=True)):
        sid = row["sample_id"]
        if i in quantised:
            name = name_of[row["object"]]
            reasoning = render_answer(text.template, name, quantised[i])
            box, box_camera = row["box"], row["annotated_camera"]
        else:
            name = name_of.get(row["object"], row["object"])
            reasoning, box, box_camera = "", None, None
        out.append({
            "sample_id": mid,
            "index": int(pos), "source": source, "kind": "robot_step",
            "source_sample_id": sid, "source_row": int(rows_of[i]), "repeat": int(rep),
            "template": template_name, "object": name, "prompt": row["instruction"],
            "answer": None, "reasoning": reasoning,
            "cameras": row["cameras"], "images": row["images"],
            "widths": row["widths"], "heights": row["heights"],
            "box": box, "box_camera": box_camera,
            "dataset": row["dataset"], "episode_id": row["episode_id"],
            "frame_index": row["frame_index"], "timestamp": row["timestamp"],
            "state": row["state"], "action": row["action"], "box_origin": row["box_origin"],
        })
    return out
