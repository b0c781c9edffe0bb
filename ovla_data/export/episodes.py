"""Robot episodes back out of a mixed set, for the episode formats (DexVLA HDF5, LeRobot).

A mixed set holds robot frames in the mixture's order, possibly several times (a source seen on
several passes). ``index_episodes`` reads only small columns to find each episode's distinct
frames in frame order; ``iter_episodes`` then reads their rows in batches of episodes whose
encoded images fit ``budget_bytes``, each batch in one ordered pass over the row groups that
hold them, so memory stays bounded however the mixture shuffled the frames.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from ovla_data.shards import ShardReader

INDEX_COLUMNS = ("kind", "source", "dataset", "episode_id", "frame_index", "timestamp")
BUDGET_BYTES = 1 << 30


@dataclass
class EpisodeRef:
    """One episode of the mixed set: its key and its frames' rows, in frame order."""

    source: str
    dataset: str
    episode_id: str
    frame_indices: list[int] = field(default_factory=list)
    rows: list[int] = field(default_factory=list)
    timestamps: list[float | None] = field(default_factory=list)

    @property
    def gaps(self) -> int:
        """Frames missing between the first and the last kept frame."""
        if not self.frame_indices:
            return 0
        return self.frame_indices[-1] - self.frame_indices[0] + 1 - len(self.frame_indices)


def index_episodes(reader: ShardReader) -> tuple[list[EpisodeRef], int, int]:
    """(episodes sorted by key, robot rows read, image-text rows read)."""
    frames: dict[tuple[str, str, str], dict[int, tuple[int, float | None]]] = {}
    robot = image = 0
    index = 0
    for batch in reader.iter_batches(INDEX_COLUMNS):
        data = batch.to_pydict()
        for kind, source, dataset, episode, frame, timestamp in zip(
                data["kind"], data["source"], data["dataset"], data["episode_id"],
                data["frame_index"], data["timestamp"], strict=True):
            if kind == "robot_step":
                robot += 1
                frames.setdefault((source, dataset or "", episode or ""), {}).setdefault(
                    int(frame), (index, timestamp))
            else:
                image += 1
            index += 1
    episodes = []
    for key in sorted(frames):
        by_frame = frames[key]
        order = sorted(by_frame)
        episodes.append(EpisodeRef(*key, frame_indices=order,
                                   rows=[by_frame[f][0] for f in order],
                                   timestamps=[by_frame[f][1] for f in order]))
    return episodes, robot, image


def iter_episodes(reader: ShardReader, episodes: Sequence[EpisodeRef],
                  columns: Sequence[str] | None = None, *,
                  budget_bytes: int = BUDGET_BYTES) -> Iterator[tuple[EpisodeRef, list[dict]]]:
    """Each episode with its rows (dicts of ``columns``), in frame order."""
    total_bytes = sum(f.bytes for f in reader.manifest.files)
    per_row = max(1, total_bytes // max(1, len(reader)))
    spans = reader.row_groups()
    starts = np.array([s.start for s in spans] + [len(reader)], dtype=np.int64)
    batch: list[EpisodeRef] = []
    batch_rows = 0
    for episode in [*episodes, None]:
        if episode is not None and (not batch or (batch_rows + len(episode.rows)) * per_row
                                    <= budget_bytes):
            batch.append(episode)
            batch_rows += len(episode.rows)
            continue
        needed = np.array(sorted({r for e in batch for r in e.rows}), dtype=np.int64)
        fetched: dict[int, dict] = {}
        groups = np.searchsorted(starts, needed, side="right") - 1
        for g in np.unique(groups):
            pick = needed[groups == g]
            span = spans[int(g)]
            table = reader.read_row_group(span.file_index, span.row_group, columns)
            for row_index, row in zip(pick.tolist(),
                                      table.take(pick - span.start).to_pylist(), strict=True):
                fetched[row_index] = row
        for e in batch:
            yield e, [fetched[r] for r in e.rows]
        fetched.clear()
        if episode is None:
            return
        batch, batch_rows = [episode], len(episode.rows)
