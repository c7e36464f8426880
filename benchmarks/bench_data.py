"""Data-layer throughput: windows/s through a DataLoader (images read per item with 0 and 2 workers, and
held in memory), write speed, bytes per demo.

    python benchmarks/bench_data.py                      # a fake file (random images: worst case for gzip)
    python benchmarks/bench_data.py --file data/one_leg.h5 --json

Reads all four policy modalities (both cameras, proprio, tactile), 2 obs steps, 16-step chunks, batch 32,
shuffled, as training does.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from cmaskill.data.collect import CollectConfig, collect
from cmaskill.data.dataset import WindowDataset
from cmaskill.data.info import describe
from cmaskill_sim import names

# the fake file is written by the tests' fake episode source (a test double, so it lives in tests/)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from fakes import FAKE_SOURCE  # noqa: E402


def windows_per_s(
    path: Path, workers: int, batches: int, batch_size: int = 32, in_memory: bool = False
) -> float:
    ds = WindowDataset(path, names.MODALITIES, mask=None, images_in_memory=in_memory)
    loader = DataLoader(
        ds, batch_size=batch_size, shuffle=True, num_workers=workers, persistent_workers=workers > 0
    )
    it = iter(loader)
    next(it)  # worker start-up and first open are not throughput
    t0 = time.perf_counter()
    seen = 0
    for _ in range(batches):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        seen += batch["action"].shape[0]
    return seen / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--file", type=Path, default=None, help="existing demo file (default: make a fake one)")
    ap.add_argument("--demos", type=int, default=8, help="fake file: demos")
    ap.add_argument("--steps", type=int, default=400, help="fake file: steps per demo")
    ap.add_argument("--image-size", type=int, default=96)
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)

    result: dict[str, object] = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = args.file
        if path is None:
            path = Path(tmp) / "fake.h5"
            cfg = CollectConfig(
                n=args.demos,
                out=str(path),
                workers=1,
                image_size=args.image_size,
                env_options={"fake_steps": args.steps},
            )
            s = collect(cfg, progress=False, source=FAKE_SOURCE)
            result["write_demos_per_s"] = round(s["demos_per_s"], 3)
            result["write_steps_per_s"] = round(s["demos_per_s"] * args.steps, 1)
        desc = describe(path)
        result["file"] = (
            str(args.file) if args.file else f"fake ({args.demos} x {args.steps} steps, {args.image_size}px)"
        )
        result["demos"] = desc["demos"]
        result["samples"] = desc["samples"]["total"]
        result["file_mb"] = round(desc["file_bytes"] / 1e6, 2)
        result["mb_per_demo"] = round(desc["file_bytes"] / 1e6 / max(desc["demos"], 1), 3)
        result["kb_per_step"] = round(desc["file_bytes"] / 1e3 / max(desc["samples"]["total"], 1), 2)
        for workers in (0, 2):
            result[f"windows_per_s_workers{workers}"] = round(windows_per_s(path, workers, args.batches), 1)
        # what training uses while the decoded images fit WindowDataset's memory budget
        t0 = time.perf_counter()
        WindowDataset(path, names.MODALITIES, mask=None, images_in_memory=True)
        result["images_to_memory_s"] = round(time.perf_counter() - t0, 2)
        result["windows_per_s_in_memory"] = round(windows_per_s(path, 0, args.batches, in_memory=True), 1)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k:>26}: {v}")


if __name__ == "__main__":
    main()
