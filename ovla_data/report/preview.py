"""A contact sheet of a shard set: thumbnails with their boxes drawn, one row per object.

Image sets get one row per object with up to ``per_object`` samples, spread evenly over the
rows that match the filters. Robot-step sets get one row per episode with up to ``per_object``
steps of the annotated camera: the keyframes first (detected boxes, solid), then propagated
steps (dashed boxes) spread over the episode, in frame order. On every thumbnail the detector's
candidates are thin yellow boxes, the chosen box is thick in its status's colour with the
object's name and score, and sim ground truth (captures) is a dashed magenta box.

Only a column projection is read to select; image bytes are read for the shown rows only. The
sheet is a PNG written atomically; ``PreviewResult`` says where each thumbnail lies, so callers
(and tests) can map a box on an image to the sheet without a window.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ovla_data.report import plot
from ovla_data.report._rows import (
    camera_index,
    check_reportable,
    chosen_score,
    image_size,
    is_robot,
    label,
    parse_statuses,
    status_of,
    truth_box,
)
from ovla_data.report.errors import ReportError
from ovla_data.shards import ShardReader

PAD = 8
"""Pixels between thumbnails, and around the sheet."""
LABEL_WIDTH = 170
"""Width of the column of row labels, left of the thumbnails."""
HEADER_HEIGHT = 44
"""Height of the title and legend band at the top."""
CAPTION_HEIGHT = 32
"""Height of the two caption lines under each thumbnail."""
MAX_PIXELS = 200_000_000
"""The largest sheet drawn (width x height)."""

BACKGROUND = (255, 255, 255)
THUMB_BACKGROUND = (48, 48, 48)
CANDIDATE_COLOR = (0, 215, 255)
"""Detector candidates: thin, yellow (all colours are BGR)."""
TRUTH_COLOR = (255, 0, 255)
"""Sim ground truth (visible box): dashed, magenta."""
STATUS_COLORS: dict[str, tuple[int, int, int]] = {
    "captured": (200, 200, 200),
    "auto": (60, 200, 0),
    "needs_review": (0, 128, 255),
    "accepted": (0, 150, 0),
    "corrected": (255, 128, 0),
    "rejected": (0, 0, 230),
    "not_visible": (140, 140, 140),
}
"""The chosen box's colour by the row's status: thick, solid (dashed when propagated)."""
KEYFRAME_COLOR = (255, 64, 160)
"""Robot steps: the caption marker of a keyframe (detected box)."""
PROPAGATED_COLOR = (170, 170, 170)
"""Robot steps: the caption marker of a step between keyframes (propagated box, or none)."""


@dataclass(frozen=True)
class PreviewCell:
    """One thumbnail: its grid place, the row it shows, and where its image lies on the sheet.

    The image's pixel (px, py) is at ``to_sheet(px, py)``: ``(x + offset[0] + px * scale,
    y + offset[1] + py * scale)``.
    """

    row: int
    column: int
    index: int
    sample_id: str
    x: int
    y: int
    scale: float
    offset: tuple[int, int]
    status: str
    frame_index: int | None = None
    keyframe: bool | None = None
    box_origin: str | None = None

    def to_sheet(self, px: float, py: float) -> tuple[int, int]:
        return (int(round(self.x + self.offset[0] + px * self.scale)),
                int(round(self.y + self.offset[1] + py * self.scale)))


@dataclass(frozen=True)
class PreviewResult:
    """What ``render_preview`` drew: the sheet's path and size, its rows and thumbnails.

    ``groups`` are the row labels top to bottom (objects, or episode ids), ``matched`` the
    number of rows (steps) matching the filters in each, ``hidden`` how many more groups
    matched than ``max_rows`` allowed.
    """

    path: Path
    kind: str
    groups: tuple[str, ...]
    matched: dict[str, int]
    hidden: int
    cells: tuple[PreviewCell, ...]
    width: int
    height: int
    thumb: int
    columns: int


def sheet_size(rows: int, columns: int, thumb: int) -> tuple[int, int]:
    """(width, height) in pixels of a sheet of ``rows`` x ``columns`` thumbnails."""
    return (LABEL_WIDTH + columns * (thumb + PAD) + PAD,
            HEADER_HEIGHT + rows * (thumb + CAPTION_HEIGHT + PAD))


def _cell_origin(row: int, column: int, thumb: int) -> tuple[int, int]:
    return (LABEL_WIDTH + PAD + column * (thumb + PAD),
            HEADER_HEIGHT + row * (thumb + CAPTION_HEIGHT + PAD))


def evenly(items: Sequence, n: int) -> list:
    """``n`` items spread evenly over ``items``, first and last included (all if fewer)."""
    if n <= 0:
        return []
    if len(items) <= n:
        return list(items)
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, n).round()]


@dataclass(frozen=True)
class _Step:
    index: int
    frame: int
    keyframe: bool


def pick_frames(steps: Sequence[_Step], n: int) -> list[_Step]:
    """An episode's steps to show: keyframes first (spread evenly if more than ``n``), then
    the other steps spread evenly to fill ``n``; in frame order."""
    steps = sorted(steps, key=lambda s: s.frame)
    keys = [s for s in steps if s.keyframe]
    if len(keys) >= n:
        return evenly(keys, n)
    rest = evenly([s for s in steps if not s.keyframe], n - len(keys))
    return sorted(keys + rest, key=lambda s: s.frame)


def _few(values: Sequence[str], limit: int = 8) -> str:
    shown = ", ".join(values[:limit])
    return shown + (f", ... ({len(values)} in all)" if len(values) > limit else "") or "none"


def _empty(reader: ShardReader, what: str, filters: list[str], objects: Counter,
           statuses: Counter, episodes: Sequence[str] = ()) -> ReportError:
    if not filters:
        return ReportError(f"{reader.directory} has no rows to preview")
    where = " and ".join(filters)
    extra = f"; episodes: {_few(list(episodes))}" if episodes else ""
    return ReportError(
        f"no {what} of {reader.directory} match {where}: objects: "
        f"{_few(sorted(objects))}; statuses: {_few(sorted(statuses))}{extra}")


def _filters(objects, statuses, episodes) -> list[str]:
    return ([f"--object {' '.join(objects)}"] if objects else []) + (
        [f"--status {' '.join(statuses)}"] if statuses else []) + (
        [f"--episode {' '.join(episodes)}"] if episodes else [])


def _select_images(reader: ShardReader, objects: tuple[str, ...], statuses: tuple[str, ...],
                   per_object: int) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    columns = ["object"] + (["status"] if "status" in reader.schema.names else [])
    groups: dict[str, list[int]] = {}
    seen_objects: Counter = Counter()
    seen_statuses: Counter = Counter()
    for i, row in enumerate(reader.iter_rows(columns=columns)):
        obj, status = label(row.get("object")), status_of(row)
        seen_objects[obj] += 1
        seen_statuses[status] += 1
        if (objects and obj not in objects) or (statuses and status not in statuses):
            continue
        groups.setdefault(obj, []).append(i)
    if not groups:
        raise _empty(reader, "rows", _filters(objects, statuses, ()), seen_objects,
                     seen_statuses)
    order = [o for o in objects if o in groups] if objects else sorted(groups)
    matched = {name: groups[name] for name in order}
    return matched, {name: evenly(groups[name], per_object) for name in order}


def _select_episodes(reader: ShardReader, objects: tuple[str, ...], statuses: tuple[str, ...],
                     episodes: tuple[str, ...], per_object: int
                     ) -> tuple[dict[str, list[int]], dict[str, list[int]], dict[str, str]]:
    names = set(reader.schema.names)
    columns = ["episode_id", "frame_index", "object"] + [
        c for c in ("status", "keyframe") if c in names]
    steps: dict[str, list[_Step]] = {}
    targets: dict[str, str] = {}
    seen_objects: Counter = Counter()
    seen_statuses: Counter = Counter()
    seen_episodes: dict[str, None] = {}
    for i, row in enumerate(reader.iter_rows(columns=columns)):
        obj, status, episode = label(row.get("object")), status_of(row), row["episode_id"]
        seen_objects[obj] += 1
        seen_statuses[status] += 1
        seen_episodes[episode] = None
        if ((objects and obj not in objects) or (statuses and status not in statuses)
                or (episodes and episode not in episodes)):
            continue
        steps.setdefault(episode, []).append(
            _Step(i, int(row["frame_index"]), bool(row.get("keyframe"))))
        targets.setdefault(episode, obj)
    if not steps:
        raise _empty(reader, "steps", _filters(objects, statuses, episodes), seen_objects,
                     seen_statuses, list(seen_episodes) if episodes else ())
    order = [e for e in episodes if e in steps] if episodes else list(steps)
    matched = {e: [s.index for s in steps[e]] for e in order}
    picked = {e: [s.index for s in pick_frames(steps[e], per_object)] for e in order}
    return matched, picked, targets


def _dashed_rect(image: np.ndarray, p1: tuple[int, int], p2: tuple[int, int], color,
                 thickness: int, dash: int = 6, gap: int = 4) -> None:
    """An axis-aligned rectangle of dashes (``dash`` pixels on, ``gap`` off), ``thickness``
    pixels wide and centred on its edges as ``cv2.rectangle`` draws them."""
    import cv2

    (x1, y1), (x2, y2) = (min(p1[0], p2[0]), min(p1[1], p2[1])), (max(p1[0], p2[0]),
                                                                  max(p1[1], p2[1]))
    lo, hi = thickness // 2, (thickness - 1) // 2
    for start in range(x1, x2 + 1, dash + gap):
        end = min(start + dash - 1, x2)
        for y in (y1, y2):
            cv2.rectangle(image, (start, y - lo), (end, y + hi), color, -1)
    for start in range(y1, y2 + 1, dash + gap):
        end = min(start + dash - 1, y2)
        for x in (x1, x2):
            cv2.rectangle(image, (x - lo, start), (x + hi, end), color, -1)


def _text_color(color) -> tuple[int, int, int]:
    b, g, r = color
    return (0, 0, 0) if 0.299 * r + 0.587 * g + 0.114 * b > 140 else (255, 255, 255)


def _decode(data: bytes | None, longest: int, thumb: int) -> np.ndarray | None:
    """BGR pixels at the smallest JPEG scale that still fills ``thumb`` (the image's longest
    side is ``longest`` pixels), or None when the bytes are not an image (a placeholder)."""
    import cv2

    from ovla_data.capture.images import reduced_color_flag

    if not data:
        return None
    pixels = cv2.imdecode(np.frombuffer(data, np.uint8), reduced_color_flag(longest, thumb))
    return pixels if pixels is not None and pixels.ndim == 3 else None


def _thumbnail(row: dict, robot: bool, thumb: int, *, propagated: bool
               ) -> tuple[np.ndarray, float, tuple[int, int]]:
    """The thumbnail with its boxes drawn, its scale and the image's offset in it."""
    import cv2

    width, height = image_size(row, robot)
    data = (row["images"][camera_index(row)] if robot else row["image"]) or {}
    pixels = _decode(data.get("bytes"), max(width, height), thumb)
    scale = thumb / max(width, height)
    tw, th = max(1, round(width * scale)), max(1, round(height * scale))
    ox, oy = (thumb - tw) // 2, (thumb - th) // 2
    cell = np.full((thumb, thumb, 3), THUMB_BACKGROUND, np.uint8)
    if pixels is None:
        plot.put_text(cell, "cannot decode", (6, thumb // 2), color=(255, 255, 255))
    else:
        interpolation = cv2.INTER_AREA if tw < pixels.shape[1] else cv2.INTER_LINEAR
        cell[oy:oy + th, ox:ox + tw] = cv2.resize(pixels, (tw, th), interpolation=interpolation)

    def corners(box: dict) -> tuple[tuple[int, int], tuple[int, int]]:
        return ((int(round(ox + box["x1"] * scale)), int(round(oy + box["y1"] * scale))),
                (int(round(ox + box["x2"] * scale)), int(round(oy + box["y2"] * scale))))

    truth = truth_box(row, robot)
    if truth is not None:
        _dashed_rect(cell, *corners(truth), TRUTH_COLOR, 2)
    for candidate in row.get("candidates") or ():
        cv2.rectangle(cell, *corners(candidate["box"]), CANDIDATE_COLOR, 1)
    box = row.get("box")
    if box is not None:
        color = STATUS_COLORS.get(status_of(row), STATUS_COLORS["captured"])
        thick = max(2, round(thumb / 96))
        p1, p2 = corners(box)
        if propagated:
            _dashed_rect(cell, p1, p2, color, thick)
        else:
            cv2.rectangle(cell, p1, p2, color, thick)
        score = chosen_score(row)
        text = plot.ascii_text(label(row.get("object")), 16) + (
            f" {score:.2f}" if score is not None else "")
        text_scale = 0.4 if thumb >= 128 else 0.3
        (text_w, text_h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, text_scale, 1)
        top = p1[1] - text_h - 6 if p1[1] - text_h - 6 >= 0 else p1[1] + thick
        left = min(max(0, p1[0]), max(0, thumb - text_w - 4))
        cv2.rectangle(cell, (left, top), (left + text_w + 4, top + text_h + 6), color, -1)
        plot.put_text(cell, text, (left + 2, top + text_h + 2), scale=text_scale,
                      color=_text_color(color))
    return cell, scale, (ox, oy)


def _caption(sheet: np.ndarray, x: int, y: int, thumb: int, row: dict, robot: bool) -> None:
    import cv2

    chars = max(4, thumb // 7)
    status = status_of(row)
    score = chosen_score(row)
    score_text = f" {score:.2f}" if score is not None else ""
    flags = list(row.get("reasons") or ()) + list(
        row.get("flags" if robot else "quality_flags") or ())
    if robot:
        origin = row.get("box_origin")
        key = bool(row.get("keyframe"))
        marker = KEYFRAME_COLOR if key else PROPAGATED_COLOR
        kind = "key" if key else ("prop" if origin == "propagated" else (origin or "step"))
        first = f"f{row['frame_index']} {kind}{score_text}"
        second = " ".join([status] + flags)
    else:
        marker = STATUS_COLORS.get(status, STATUS_COLORS["captured"])
        first = f"{status}{score_text}"
        second = ",".join(flags) or row["sample_id"]
    cv2.rectangle(sheet, (x, y + 4), (x + 9, y + 13), marker, -1)
    plot.put_text(sheet, plot.ascii_text(first, chars - 2), (x + 13, y + 13), scale=0.38)
    plot.put_text(sheet, plot.ascii_text(second, chars), (x, y + 27), scale=0.35,
                  color=(90, 90, 90))


def _legend(sheet: np.ndarray, robot: bool) -> None:
    import cv2

    x, y = PAD, 34
    cv2.rectangle(sheet, (x, y - 8), (x + 18, y + 2), CANDIDATE_COLOR, 1)
    plot.put_text(sheet, "candidates", (x + 24, y), scale=0.38)
    x += 110
    for name in ("auto", "needs_review", "accepted", "corrected"):
        cv2.rectangle(sheet, (x, y - 8), (x + 18, y + 2), STATUS_COLORS[name], 3)
        plot.put_text(sheet, name, (x + 24, y), scale=0.38)
        x += 30 + plot.text_width(name, 0.38)
    _dashed_rect(sheet, (x, y - 8), (x + 18, y + 2), TRUTH_COLOR, 2, dash=4, gap=3)
    plot.put_text(sheet, "sim truth", (x + 24, y), scale=0.38)
    x += 100
    if robot:
        for color, name in ((KEYFRAME_COLOR, "keyframe (solid)"),
                            (PROPAGATED_COLOR, "propagated (dashed)")):
            cv2.rectangle(sheet, (x, y - 8), (x + 9, y + 1), color, -1)
            plot.put_text(sheet, name, (x + 14, y), scale=0.38)
            x += 24 + plot.text_width(name, 0.38)


def render_preview(
    shardset: str | Path,
    out: str | Path,
    *,
    objects: Sequence[str] = (),
    statuses: Sequence[str] = (),
    episodes: Sequence[str] = (),
    per_object: int = 8,
    thumb: int = 256,
    max_rows: int = 50,
) -> PreviewResult:
    """Draw a contact sheet of ``shardset`` into the PNG ``out``.

    ``objects``, ``statuses`` (``needs_review`` or ``needs-review``) and ``episodes`` (robot
    steps) filter the rows; ``per_object`` thumbnails of ``thumb`` pixels per sheet row (image
    sets: per object; robot sets: per episode); at most ``max_rows`` sheet rows. No matching
    row is a ``ReportError``.

    Examples:
        >>> result = render_preview("data/annotated", "sheet.png", statuses=["needs_review"])
        >>> result.groups, (result.width, result.height)
    """
    import cv2

    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ReportError(f"--out {out} must be a .png file")
    if out.is_dir():
        raise ReportError(f"--out {out} is a directory: give the sheet's file name")
    parent = next((p for p in out.parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise ReportError(f"--out {out}: {parent} is a file, not a folder")
    if per_object < 1 or max_rows < 1:
        raise ReportError("--per-object and --max-rows must be at least 1")
    if not 32 <= thumb <= 2048:
        raise ReportError(f"--thumb must be 32 to 2048 pixels, got {thumb}")
    reader = ShardReader(shardset)
    check_reportable(reader)
    robot = is_robot(reader)
    objects = tuple(dict.fromkeys(objects))
    statuses = parse_statuses(statuses)
    episodes = tuple(dict.fromkeys(episodes))
    if episodes and not robot:
        raise ReportError(f"--episode applies to robot-step sets; {reader.directory} is an "
                          "image set")
    if robot:
        matched, picked, targets = _select_episodes(reader, objects, statuses, episodes,
                                                    per_object)
    else:
        matched, picked = _select_images(reader, objects, statuses, per_object)
        targets = {}
    names = list(picked)[:max_rows]
    hidden = len(picked) - len(names)
    columns = min(per_object, max(len(picked[n]) for n in names))
    width, height = sheet_size(len(names), columns, thumb)
    if width * height > MAX_PIXELS:
        raise ReportError(f"the sheet would be {width}x{height} pixels: lower --thumb, "
                          "--per-object or --max-rows")
    sheet = np.full((height, width, 3), BACKGROUND, np.uint8)
    what = "steps" if robot else "rows"
    shown = sum(len(picked[n]) for n in names)
    plot.put_text(sheet, f"{reader.directory.name}: {reader.manifest.row_model}, {shown} of "
                         f"{len(reader)} {what}" + (
                             f" ({hidden} more {'episodes' if robot else 'objects'} not "
                             "shown)" if hidden else ""),
                  (PAD, 16), scale=0.45)
    _legend(sheet, robot)
    places = {index: (r, c) for r, name in enumerate(names)
              for c, index in enumerate(picked[name])}
    cells = []
    wanted = [n for n in reader.schema.names if n != "truth"]
    if "truth" in reader.schema.names:  # the visible box, without the masks' bytes
        wanted.append("truth.list.element.modal" if robot else "truth.modal")
    for index in sorted(places):  # in set order: each row group is read once
        r, c = places[index]
        row = reader.row(index, columns=wanted)
        x, y = _cell_origin(r, c, thumb)
        propagated = robot and row.get("box_origin") == "propagated"
        image, scale, offset = _thumbnail(row, robot, thumb, propagated=propagated)
        sheet[y:y + thumb, x:x + thumb] = image
        _caption(sheet, x, y + thumb, thumb, row, robot)
        cells.append(PreviewCell(
            row=r, column=c, index=index, sample_id=row["sample_id"], x=x, y=y, scale=scale,
            offset=offset, status=status_of(row),
            frame_index=row.get("frame_index") if robot else None,
            keyframe=bool(row.get("keyframe")) if robot else None,
            box_origin=row.get("box_origin") if robot else None))
    for r, name in enumerate(names):
        _, y = _cell_origin(r, 0, thumb)
        if r:
            cv2.line(sheet, (PAD, y - PAD // 2), (width - PAD, y - PAD // 2), (220, 220, 220), 1)
        plot.put_text(sheet, plot.ascii_text(name, 22), (PAD, y + 16), scale=0.45,
                      thickness=1)
        lines = [f"{len(matched[name])} {what}"]
        if robot:
            lines = [f"object: {targets.get(name, '-')}", *lines]
        for k, line in enumerate(lines):
            plot.put_text(sheet, plot.ascii_text(line, 26), (PAD, y + 34 + 16 * k), scale=0.38,
                          color=(90, 90, 90))
    path = plot.write_png(out, sheet)
    cells.sort(key=lambda cell: (cell.row, cell.column))
    return PreviewResult(path=path, kind=reader.kind, groups=tuple(names),
                         matched={n: len(matched[n]) for n in names}, hidden=hidden,
                         cells=tuple(cells), width=width, height=height, thumb=thumb,
                         columns=columns)
