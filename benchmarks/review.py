"""Review latency: time from a decision to the next sample being logged to the viewer.

Run: python benchmarks/review.py [--rows 512] [--size 1280x720] [--think-ms 0] [--kind robot]

Writes an annotated set of synthetic photo-like JPEGs (default 1280x720, four 128-row row
groups, scores drawn at random so the lowest-confidence-first queue jumps between row groups),
then runs a scripted session (accept, choose, edit in turn) with each viewer sink: none (the
corrections log's fsync and the next row's read only: the baseline), save (an .rrd) and serve
(a real ``rerun --serve-web`` on 127.0.0.1, streamed over gRPC). For each it prints the median
and p95 of the seconds from a decision to the next sample logged, and the ratio to the
baseline. ``--think-ms`` waits that long before each decision, as a person does, which gives
the prefetcher time to read the next sample ahead. The goal is a p95 of at most 50 ms.
``--kind robot`` reviews robot episodes instead (20 steps, three cameras, keyframes every 5
steps, all needing review): each sample logs every camera, and an episode's first sample its
keyframes too.
"""

from __future__ import annotations

import argparse
import io
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def photo_jpeg(width: int, height: int, seed: int, base: np.ndarray | None = None) -> bytes:
    """A JPEG that compresses like a photo: gradients, shapes, mild noise (about 200 KB at
    1280x720)."""
    import cv2

    rng = np.random.default_rng(seed)
    if base is None:
        base = gradient(width, height)
    image = base.copy()
    for _ in range(12):
        x1, y1 = int(rng.integers(0, width - 50)), int(rng.integers(0, height - 50))
        x2, y2 = x1 + int(rng.integers(20, width // 3)), y1 + int(rng.integers(20, height // 3))
        color = tuple(int(c) for c in rng.integers(0, 255, 3))
        cv2.rectangle(image, (x1, y1), (x2, y2), color, -1)
    noise = rng.integers(-8, 9, image.shape, dtype=np.int16)
    image = np.clip(image.astype(np.int16) + noise, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def gradient(width: int, height: int) -> np.ndarray:
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    base = np.stack([x / width * 200, y / height * 180, (x + y) / (width + height) * 220], -1)
    return base.astype(np.uint8)


def write_set(path: Path, rows: int, width: int, height: int) -> int:
    from ovla_data.records import AnnotatedImage, Box, Candidate, Image, Provenance, make_sample_id
    from ovla_data.shards import ShardWriter

    rng = np.random.default_rng(0)
    base = gradient(width, height)
    total = 0
    with ShardWriter(path, AnnotatedImage, command="benchmark") as writer:
        for i in range(rows):
            data = photo_jpeg(width, height, i, base)
            total += len(data)
            score = float(rng.uniform(0.05, 0.5))
            box = Box(x1=width * 0.2, y1=height * 0.2, x2=width * 0.6, y2=height * 0.7)
            other = Box(x1=width * 0.5, y1=height * 0.1, x2=width * 0.9, y2=height * 0.5)
            writer.write(AnnotatedImage(
                sample_id=make_sample_id("bench", str(i)), object="mug", source="phone",
                image=Image(bytes=data), width=width, height=height,
                candidates=[Candidate(box=box, score=score, query="mug"),
                            Candidate(box=other, score=score * 0.9, query="mug")],
                box=box, provenance=Provenance(source="model", detector="fixed", score=score),
                status="needs_review", reasons=["low_score"]))
    return total // rows


def write_robot_set(path: Path, rows: int, width: int, height: int) -> int:
    from ovla_data.records import (
        AnnotatedRobotStep,
        Box,
        Candidate,
        Image,
        Provenance,
        make_sample_id,
    )
    from ovla_data.shards import ShardWriter

    rng = np.random.default_rng(0)
    base = gradient(width, height)
    cameras = ["left", "right", "wrist"]
    total = 0
    with ShardWriter(path, AnnotatedRobotStep, command="benchmark") as writer:
        for i in range(rows):
            episode, frame = divmod(i, 20)
            images = [photo_jpeg(width, height, 3 * i + k, base) for k in range(3)]
            total += sum(len(d) for d in images)
            keyframe = frame % 5 == 0 or frame == 19
            score = float(rng.uniform(0.05, 0.5))
            box = Box(x1=width * 0.2 + frame, y1=height * 0.2, x2=width * 0.6 + frame,
                      y2=height * 0.7)
            writer.write(AnnotatedRobotStep(
                sample_id=make_sample_id("bench-robot", str(i)), dataset="bench",
                episode_id=f"episode_{episode:06d}", frame_index=frame, timestamp=frame / 10,
                instruction="move to the mug", object="mug", state=[0.0] * 5,
                action=[0.0] * 5, cameras=cameras, images=[Image(bytes=d) for d in images],
                widths=[width] * 3, heights=[height] * 3, annotated_camera="right",
                candidates=[Candidate(box=box, score=score, query="mug")] if keyframe else [],
                box=box, provenance=Provenance(source="model", detector="fixed", score=score),
                status="needs_review", reasons=["low_score"], keyframe=keyframe,
                box_origin="detected" if keyframe else "propagated"))
    return total // (3 * rows)


class Thinking:
    """A decider that waits ``seconds`` before each scripted decision, like a person."""

    def __init__(self, inner, seconds: float) -> None:
        self.inner, self.seconds = inner, seconds
        self.interactive = False
        self.where = inner.where

    def next_command(self, sample):
        if self.seconds:
            time.sleep(self.seconds)
        return self.inner.next_command(sample)

    def close(self) -> None:
        pass


def run(annotated: Path, work: Path, viewer_mode: str, rows: int, width: int,
        think: float, kind: str = "image") -> list[float]:
    from ovla_data.review.log import CorrectionsLog
    from ovla_data.review.queue import QueueSpec, SampleLoader, build_queue
    from ovla_data.review.session import LineDecider, ReviewSession
    from ovla_data.review.viewer import ReviewViewer, free_port
    from ovla_data.shards import ShardReader

    reader = ShardReader(annotated)
    queue = build_queue(reader, QueueSpec())
    commands = ["accept", "choose 2" if kind == "image" else "accept",
                f"edit 10 10 {width // 2} 300"]
    script = "\n".join(commands[k % 3] for k in range(rows)) + "\n"
    save = work / f"{viewer_mode}.rrd" if viewer_mode == "save" else None
    viewer = ReviewViewer.open(viewer_mode, save=save, port=free_port(), web_port=free_port())
    log_path = work / f"{viewer_mode}.corrections.jsonl"
    try:
        with CorrectionsLog(log_path, reviewer="bench") as log:
            decider = Thinking(LineDecider(io.StringIO(script), "script"), think)
            session = ReviewSession(queue, SampleLoader(reader, queue), log, decider,
                                    viewer=viewer)
            summary = session.run()
    finally:
        viewer.close()
    return summary.latencies


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=512)
    parser.add_argument("--size", default="1280x720")
    parser.add_argument("--think-ms", type=float, default=0.0)
    parser.add_argument("--viewers", default="none,save,serve")
    parser.add_argument("--kind", choices=("image", "robot"), default="image")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    sys.path.insert(0, str(ROOT))
    with tempfile.TemporaryDirectory(prefix="ovla-review-bench-") as tmp:
        work = Path(tmp)
        start = time.perf_counter()
        writer = write_robot_set if args.kind == "robot" else write_set
        mean_bytes = writer(work / "annotated", args.rows, width, height)
        took = time.perf_counter() - start
        print(f"{args.rows} {args.kind} rows at {width}x{height}, JPEG "
              f"{mean_bytes / 1024:.0f} KiB on average (written in {took:.1f} s); think time "
              f"{args.think_ms:g} ms")
        baseline = None
        for mode in args.viewers.split(","):
            latencies = np.asarray(run(work / "annotated", work, mode, args.rows, width,
                                       args.think_ms / 1000, args.kind)) * 1000
            median = statistics.median(latencies)
            p95 = float(np.percentile(latencies, 95))
            baseline = baseline or median
            verdict = "ok" if p95 <= 50 else "OVER the 50 ms goal"
            print(f"viewer {mode:5s}: decision -> next sample logged: median {median:6.2f} ms,"
                  f" p95 {p95:6.2f} ms, max {latencies.max():6.2f} ms "
                  f"({median / baseline:4.2f}x the log-only median; {verdict})")


if __name__ == "__main__":
    main()
