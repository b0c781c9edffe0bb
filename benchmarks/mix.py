"""Mixing throughput, exactness and memory: MixtureDataset vs HF interleave vs a bare scan.

Run: python benchmarks/mix.py [--rows 100000] [--row-bytes 40000] [--rss-rows 100000,1000000]

Writes two synthetic robot-step shard sets (one camera, ``--row-bytes`` of JPEG-sized image
bytes per row; the same schema, so HF ``interleave_datasets`` can mix them) holding 10/11 and
1/11 of ``--rows``, so one anchor epoch of a 10 : 1 mixture reads every row once. Then, in one
run and each in a fresh process (for its peak RSS):

- bare: a pyarrow scan of all shards to Python rows, the columns a mixed sample needs (the
  limit: nothing can read the rows faster);
- mixture: one epoch of ``MixtureDataset`` (images not decoded), its worst prefix ratio error,
  and whether the sequence is the same through a DataLoader with 0 and 2 workers;
- hf: ``datasets`` streaming ``interleave_datasets(probabilities=[10/11, 1/11], seed=0)``
  (images not decoded), the same measures.

Rates are the best of ``--repeats`` alternating runs. Then the peak RSS of ``MixtureDataset``
over sets of each ``--rss-rows`` size (one epoch each). Goals: mixture >= 0.8x bare, a prefix
error under one sample everywhere, the same sequence for any workers, RSS flat in the rows
(under 500 MB).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = (10, 1)
NAMES = ("robot", "sim")


# ---- data ---------------------------------------------------------------------------------


def write_source(path: Path, rows: int, row_bytes: int, name: str, seed: int) -> None:
    import numpy as np

    from ovla_data.records import AnnotatedRobotStep, make_sample_id
    from ovla_data.shards import ShardWriter

    rng = np.random.default_rng(seed)
    blob = b"\xff\xd8\xff\xe0" + rng.integers(0, 256, 4 * row_bytes, dtype=np.uint8).tobytes()
    with ShardWriter(path, AnnotatedRobotStep, command="benchmarks/mix.py", validate=False,
                     row_group_rows=128) as writer:
        for i in range(rows):
            episode, frame = divmod(i, 200)
            offset = (i * 7919) % (3 * row_bytes)
            writer.write({
                "sample_id": make_sample_id(name, str(i)), "dataset": name,
                "episode_id": f"episode_{episode:06d}", "frame_index": frame,
                "timestamp": frame / 10, "instruction": "move to the apple", "object": "apple",
                "object_from": "instruction", "state": [0.1] * 7, "action": [0.2] * 7,
                "cameras": ["wrist"],
                "images": [{"bytes": blob[offset:offset + row_bytes], "path": None}],
                "widths": [640], "heights": [480], "annotated_camera": "wrist", "truth": [],
                "flags": [], "candidates": [],
                "box": {"x1": 10.0 + frame, "y1": 20.0, "x2": 300.0, "y2": 400.0},
                "provenance": {"source": "model", "detector": "bench", "model_id": None,
                               "revision": None, "prompt": None, "score": 0.9,
                               "threshold": None, "auto_accept": None, "reviewer": None,
                               "decided_at": None, "replaced": None},
                "status": "auto", "reasons": [], "box_origin": "detected", "keyframe": False,
            })


def make_sets(folder: Path, rows: int, row_bytes: int) -> list[Path]:
    """Two sources holding 10/11 and 1/11 of ``rows`` (written once, reused)."""
    minority = rows * WEIGHTS[1] // sum(WEIGHTS)
    sizes = (rows - minority, minority)
    paths = []
    for i, (name, n) in enumerate(zip(NAMES, sizes, strict=True)):
        path = folder / f"{name}-{rows}-{row_bytes}"
        if not (path / "manifest.json").is_file():
            shutil.rmtree(path, ignore_errors=True)
            write_source(path, n, row_bytes, name, seed=i)
        paths.append(path)
    return paths


def spec_of(paths: list[Path]) -> dict:
    return {"seed": 0, "source": [
        {"name": NAMES[0], "path": str(paths[0]), "weight": WEIGHTS[0], "anchor": True},
        {"name": NAMES[1], "path": str(paths[1]), "weight": WEIGHTS[1]}]}


# ---- measures (each run in its own process) -----------------------------------------------


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def prefix_error(minority: list[bool]) -> dict:
    """Worst |count - n w / W| over every prefix, and the minority's relative error at n."""
    import numpy as np

    hits = np.cumsum(np.asarray(minority, dtype=np.int64))
    n = np.arange(1, len(hits) + 1)
    target = n * WEIGHTS[1] / sum(WEIGHTS)
    error = np.abs(hits - target)
    at = {}
    for k in (1100, 11000, 110000, len(hits)):
        if k <= len(hits):
            at[str(k)] = float(abs(hits[k - 1] - target[k - 1]) / target[k - 1])
    return {"worst_samples": float(error.max()), "relative_at": at}


def run_bare(paths: list[Path]) -> dict:
    import pyarrow.parquet as pq

    from ovla_data.mix.sources import ROBOT_COLUMNS

    base = peak_rss_mb()
    files = [p for path in paths for p in sorted(path.glob("part-*.parquet"))]
    start, cpu = time.perf_counter(), time.process_time()
    rows = 0
    for file in files:
        for batch in pq.ParquetFile(file).iter_batches(columns=list(ROBOT_COLUMNS),
                                                       batch_size=1024):
            rows += len(batch.to_pylist())
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    return {"rows": rows, "rate": rows / wall, "cpu_rate": rows / cpu, "rss_mb": peak_rss_mb(),
            "base_mb": base}


def run_mixture(paths: list[Path], check_workers: bool) -> dict:
    from ovla_data.mix import Mixture, MixtureDataset

    spec = spec_of(paths)
    start = time.perf_counter()
    mixture = Mixture(spec)
    plan = time.perf_counter() - start
    base = peak_rss_mb()
    dataset = MixtureDataset(spec, decode="bytes", mixture=mixture)
    minority = []
    start, cpu = time.perf_counter(), time.process_time()
    for sample in dataset:
        minority.append(sample["source"] == NAMES[1])
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    out = {"rows": len(minority), "rate": len(minority) / wall,
           "cpu_rate": len(minority) / cpu, "plan_s": plan,
           "rss_mb": peak_rss_mb(), "base_mb": base, "error": prefix_error(minority)}
    if check_workers:
        from torch.utils.data import DataLoader

        from ovla_data.mix import collate

        sequences = []
        for workers in (0, 2):
            dataset = MixtureDataset(spec, block_size=32, decode="bytes", mixture=mixture)
            loader = DataLoader(dataset, batch_size=32, num_workers=workers, collate_fn=collate)
            seq = []
            for batch in loader:
                seq.extend(zip(batch["source"], batch["source_row"], strict=True))
                if len(seq) >= 5000:
                    break
            sequences.append(seq[:5000])
        out["same_for_workers"] = sequences[0] == sequences[1]
    return out


def run_hf(paths: list[Path], check_workers: bool) -> dict:
    import datasets

    from ovla_data.mix.sources import ROBOT_COLUMNS

    datasets.disable_progress_bars()
    base = peak_rss_mb()

    def stream():
        parts = []
        for path in paths:
            ds = datasets.load_dataset("parquet", data_files=sorted(
                str(p) for p in path.glob("part-*.parquet")), split="train", streaming=True)
            parts.append(ds.select_columns(list(ROBOT_COLUMNS)).decode(False))
        total = sum(WEIGHTS)
        return datasets.interleave_datasets(parts, probabilities=[w / total for w in WEIGHTS],
                                            seed=0, stopping_strategy="first_exhausted")

    minority = []
    start, cpu = time.perf_counter(), time.process_time()
    for row in stream():
        minority.append(row["dataset"] == NAMES[1])
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    out = {"rows": len(minority), "rate": len(minority) / wall,
           "cpu_rate": len(minority) / cpu, "rss_mb": peak_rss_mb(),
           "base_mb": base, "error": prefix_error(minority)}
    if check_workers:
        from torch.utils.data import DataLoader

        sequences = []
        for workers in (0, 2):
            loader = DataLoader(stream(), batch_size=32, num_workers=workers,
                                collate_fn=lambda b: b)
            seq = []
            for batch in loader:
                seq.extend((r["dataset"], r["sample_id"]) for r in batch)
                if len(seq) >= 5000:
                    break
            sequences.append(seq[:5000])
        out["same_for_workers"] = sequences[0] == sequences[1]
    return out


def child(args: argparse.Namespace) -> None:
    paths = [Path(p) for p in args.paths]
    result = {"bare": run_bare, "mixture": run_mixture, "hf": run_hf}[args.child](
        paths, *(() if args.child == "bare" else (args.check_workers,)))
    sys.stdout.write(json.dumps(result) + "\n")


def measure(what: str, paths: list[Path], check_workers: bool = False) -> dict:
    cmd = [sys.executable, __file__, "--child", what, "--paths", *map(str, paths)]
    if check_workers:
        cmd.append("--check-workers")
    out = subprocess.run(cmd, capture_output=True, text=True, check=False,
                         env={**os.environ, "PYTHONWARNINGS": "ignore"})
    if out.returncode != 0:
        raise SystemExit(f"{what} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


# ---- report -------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=100_000)
    parser.add_argument("--row-bytes", type=int, default=40_000)
    parser.add_argument("--rss-rows", default="100000,1000000")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--dir", type=Path, default=None,
                        help="Keep the synthetic sets here (default: a temporary folder).")
    parser.add_argument("--no-hf", action="store_true")
    parser.add_argument("--child", choices=["bare", "mixture", "hf"], help=argparse.SUPPRESS)
    parser.add_argument("--paths", nargs="*", help=argparse.SUPPRESS)
    parser.add_argument("--check-workers", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    folder = args.dir or Path(tempfile.mkdtemp(prefix="ovla-mix-bench-"))
    folder.mkdir(parents=True, exist_ok=True)
    try:
        report(args, folder)
    finally:
        if args.dir is None:
            shutil.rmtree(folder, ignore_errors=True)


def report(args: argparse.Namespace, folder: Path) -> None:
    start = time.perf_counter()
    paths = make_sets(folder, args.rows, args.row_bytes)
    print(f"data: {args.rows:,} rows of {args.row_bytes:,} image bytes in two sources 10 : 1 "
          f"(written in {time.perf_counter() - start:.0f} s), {os.cpu_count()} cores")
    measure("bare", paths)  # warm the page cache
    runs: dict[str, list[dict]] = {"bare": [], "mixture": [], "hf": []}
    for i in range(args.repeats):
        runs["bare"].append(measure("bare", paths))
        runs["mixture"].append(measure("mixture", paths, check_workers=i == 0))
        if not args.no_hf and i == 0:
            runs["hf"].append(measure("hf", paths, check_workers=True))
    best = {k: max(v, key=lambda r: r["rate"]) for k, v in runs.items() if v}
    checked = {k: next((r["same_for_workers"] for r in v if "same_for_workers" in r), "-")
               for k, v in runs.items() if v}
    print(f"\n{'method':<10}{'rows/s':>9}{'vs bare':>9}{'cpu rows/s':>12}{'vs bare':>9}"
          f"{'worst prefix error':>20}{'rel. error at 1.1k / 11k':>26}{'same for 0/2 workers':>22}"
          f"{'peak RSS':>10}")
    for name, r in best.items():
        err = r.get("error")
        rel = " / ".join(f"{100 * err['relative_at'].get(k, float('nan')):.1f}%"
                         for k in ("1100", "11000")) if err else "-"
        worst = f"{err['worst_samples']:.2f} samples" if err else "-"
        print(f"{name:<10}{r['rate']:>9,.0f}{r['rate'] / best['bare']['rate']:>8.2f}x"
              f"{r['cpu_rate']:>12,.0f}{r['cpu_rate'] / best['bare']['cpu_rate']:>8.2f}x"
              f"{worst:>20}{rel:>26}{str(checked[name]):>22}{r['rss_mb']:>8.0f} MB")
    rates = {k: [round(r["rate"]) for r in v] for k, v in runs.items() if v}
    print(f"\nall runs (rows/s): {rates}")
    if "hf" in best:
        print(f"mixture / hf: {best['mixture']['rate'] / best['hf']['rate']:.1f}x")
    print(f"mixture planning (scan of the sources' small columns): "
          f"{best['mixture']['plan_s']:.2f} s")
    print("\npeak RSS of one MixtureDataset epoch by source size (after the imports, torch "
          f"included, and planning: {best['mixture']['base_mb']:.0f} MB):")
    for rows in (int(r) for r in args.rss_rows.split(",") if r):
        need = rows * args.row_bytes * 1.1
        free = shutil.disk_usage(folder).free
        row_bytes = args.row_bytes
        written_before = all((folder / f"{name}-{rows}-{row_bytes}" / "manifest.json").is_file()
                             for name in NAMES)
        if not written_before and need > free - 10 * 2**30:
            row_bytes = max(1000, int((free - 10 * 2**30) / rows / 1.1))
            print(f"  (only {free / 2**30:.0f} GiB free: {rows:,} rows get {row_bytes:,} bytes)")
        start = time.perf_counter()
        rss_paths = make_sets(folder, rows, row_bytes)
        written = time.perf_counter() - start
        r = measure("mixture", rss_paths)
        print(f"  {rows:>9,} rows x {row_bytes:,} B: {r['rss_mb']:6.0f} MB peak, "
              f"{r['rate']:,.0f} rows/s, worst prefix error {r['error']['worst_samples']:.2f}, "
              f"plan {r['plan_s']:.1f} s (data written in {written:.0f} s)")
        if rows != args.rows and args.dir is None:
            for path in rss_paths:
                shutil.rmtree(path, ignore_errors=True)


if __name__ == "__main__":
    main()
