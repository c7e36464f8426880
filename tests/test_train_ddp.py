"""DDP: the same train() under torchrun with 2 CPU processes (gloo) ends with identical weights."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from test_train_fakes import write_demo_file

WORKER = textwrap.dedent(
    """
    import hashlib, json, os, sys
    import torch
    torch.set_num_threads(1)
    from cmaskill.train import TrainConfig, train

    data, out, report = sys.argv[1:4]
    cfg = TrainConfig(data=data, out=out, steps=4, batch_size=4, eval_every=2, log_every=1, val_items=8,
                      mse_items=2, modalities="front_rgb,proprio", device="cpu",
                      policy={"down_dims": [16, 32, 64], "token_dim": 32, "conv_width": 8, "step_embed_dim": 16})
    result = train(cfg, progress=False)
    digest = hashlib.sha256()
    for key, value in sorted(result.policy.state_dict().items()):
        digest.update(key.encode()); digest.update(value.detach().cpu().numpy().tobytes())
    rank = os.environ["RANK"]
    with open(f"{report}.{rank}", "w") as f:
        json.dump({"hash": digest.hexdigest(), "world_size": result.world_size, "steps": result.steps}, f)
    """
)


@pytest.mark.slow
def test_two_cpu_processes_end_with_identical_weights(tmp_path: Path) -> None:
    import json

    data = write_demo_file(tmp_path / "demo.h5", n_demos=3, steps=24)
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    report = tmp_path / "report"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        str(script),
        str(data),
        str(tmp_path / "run"),
        str(report),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    reports = [json.loads(Path(f"{report}.{r}").read_text()) for r in (0, 1)]
    assert reports[0]["world_size"] == 2 and reports[0]["hash"] == reports[1]["hash"]
    assert (tmp_path / "run" / "done.json").is_file()  # rank 0 wrote the run dir
