"""Suite-wide settings.

Tests use tiny models, for which torch's intra-op threads only add synchronisation cost; on a loaded
2-core machine OpenMP spin-waiting made a 16-channel conv1d ~1000x slower (15 ms a call). One thread
keeps the suite fast and its timings stable. Subprocesses the tests start inherit the env variables.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)
