"""``MixedSample``: one row of a mixed shard set, the unit every trainer export starts from.

A mixed row is self-contained: the source's images (all cameras of a robot step, the image of
an image-text pair), the rendered text (``prompt`` and ``answer`` for image-text pairs,
``prompt`` and ``reasoning`` for robot steps) and, for robot steps, state and action. It keeps
the canonical pixel ``box`` (on the camera ``box_camera``) beside the rendered strings, so an
export can re-render or convert it, and its lineage: the source's name, row index and
``source_sample_id``. ``sample_id`` is unique within the set (a source row seen on its second
pass over the source gets another id than on its first); ``index`` is the position in the mixed
sequence.

This module is imported by ``ovla_data.records.row_model`` when a manifest names
``MixedSample``, so it must stay light (no torch).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Literal

from pydantic import Field

from ovla_data.records import Box, Image, Record, register_row_model

__all__ = ["MixedSample", "SourceKind"]

SourceKind = Literal["image", "robot_step"]


class MixedSample(Record):
    """One sample of the mixed sequence (see the module docstring for the fields' meaning).

    ``reasoning`` is the robot step's localisation text: the target's box rendered in the
    grounding template, or ``""`` (an explicit empty reasoning) when the target is not visible;
    None for image-text rows. ``answer`` is the grounding answer of an image-text row, None for
    robot rows.
    """

    sample_id: str
    index: int = Field(ge=0)
    source: str
    kind: SourceKind
    source_sample_id: str
    source_row: int = Field(ge=0)
    repeat: int = Field(ge=0)
    template: str
    object: str | None = None
    prompt: str
    answer: str | None = None
    reasoning: str | None = None
    cameras: list[str]
    images: list[Image]
    widths: list[int]
    heights: list[int]
    box: Box | None = None
    box_camera: str | None = None
    dataset: str | None = None
    episode_id: str | None = None
    frame_index: int | None = None
    timestamp: float | None = None
    state: list[float] = Field(default_factory=list)
    action: list[float] = Field(default_factory=list)
    box_origin: str | None = None

    def iter_boxes(self) -> Iterator[tuple[str, Box, int, int]]:
        if self.box is not None and self.box_camera in self.cameras:
            i = self.cameras.index(self.box_camera)
            yield "box", self.box, self.widths[i], self.heights[i]


register_row_model(MixedSample, "mixed")
