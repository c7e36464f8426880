"""Benchmark: `cmaskill segment` defaults (every method x feature set, k selection 2..12, Screw split,
t-SNE) on 50 synthetic demos of ~400 steps with a 1024-d CMA embedding (2 steps x 4 modalities x 128).

Target: <= 60 s after `attend`. Run: ``python benchmarks/bench_segment.py [--demos 50]``.
Prints one JSON line: wall seconds for writing the file (not timed against the target) and for segment.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from cmaskill.segment.run import SegmentConfig, segment
from cmaskill.segment.synthetic import write_attention_file


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=int, default=50)
    ap.add_argument("--steps", type=int, default=400, help="mean steps per demo")
    ap.add_argument("--emb-dim", type=int, default=1024)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        # 7 phase lengths per demo (Screw counts twice), each uniform in [m/2, 3m/2]
        att = write_attention_file(
            str(Path(tmp) / "attention.h5"),
            n_demos=args.demos,
            mean_len=args.steps // 7,
            emb_dim=args.emb_dim,
        )
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = segment(SegmentConfig(attention=att, out=str(Path(tmp) / "segments.h5")))
        t_seg = time.perf_counter() - t0
    best = res.best["metrics"]
    print(
        json.dumps(
            {
                "demos": args.demos,
                "emb_dim": args.emb_dim,
                "write_s": round(t_write, 2),
                "segment_s": round(t_seg, 2),
                "stages_s": res.timings,
                "rows": len(res.rows),
                "best": f"{res.best['method']}/{res.best['features']}",
                "best_mof": best.get("mof"),
                "target_s": 60,
                "ok": t_seg <= 60,
            }
        )
    )


if __name__ == "__main__":
    main()
