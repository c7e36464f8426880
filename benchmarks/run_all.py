"""One entry point for every performance figure cmaskill tracks.

Runs each ``benchmarks/bench_*.py`` in its own process (so one's threads or caches never colour
another's figures), after printing the machine description, and ends with the list of scripts that
failed. Usage::

    python benchmarks/run_all.py            # all benchmarks
    python benchmarks/run_all.py sim train  # only bench_sim.py and bench_train.py
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def machine_description() -> str:
    """CPU model, core count, memory and the library versions that move the figures."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kib = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f", {kib / 2**20:.0f} GiB RAM"
    except (OSError, ValueError, IndexError):
        pass
    import numpy
    import torch

    import cmaskill

    return (
        f"{cpu}, {os.cpu_count()} cores{mem}; Python {platform.python_version()}, torch {torch.__version__}, "
        f"numpy {numpy.__version__}, cmaskill {cmaskill.__version__}; CUDA available: {torch.cuda.is_available()}"
    )


def main(argv: list[str]) -> int:
    wanted = set(argv)
    scripts = sorted(
        p for p in HERE.glob("bench_*.py") if not wanted or p.stem.removeprefix("bench_") in wanted
    )
    print("# cmaskill benchmarks")
    print(f"machine: {machine_description()}")
    print(f"date: {time.strftime('%Y-%m-%d %H:%M:%S %Z')}\n")
    failed = []
    for script in scripts:
        print(f"## {script.stem}", flush=True)
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, str(script)], cwd=HERE.parent)
        print(f"({script.name}: {time.perf_counter() - start:.1f} s wall)\n", flush=True)
        if proc.returncode != 0:
            failed.append(script.name)
    if failed:
        print("failed: " + ", ".join(failed))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
