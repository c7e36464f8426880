"""DDP: the same train() under torchrun with 2 CPU processes (gloo) ends with identical weights, and a
run killed between checkpoints and resumed ends as the uninterrupted one."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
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


RESUMABLE = textwrap.dedent(
    """
    import sys
    import torch
    torch.set_num_threads(1)
    import cmaskill.train as train_mod
    from test_train_fakes import RandomisedWindows

    data, out, kill_items, resume = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "1"
    train_mod.WindowDataset = RandomisedWindows  # items draw from every generator of each rank
    RandomisedWindows.KILL = {"items": kill_items} if kill_items else None
    cfg = train_mod.TrainConfig(data=data, out=out, steps=8, batch_size=4, eval_every=4, log_every=1,
                                val_items=8, mse_items=2, checkpoint_every=3, modalities="proprio",
                                device="cpu", resume=resume, primitive_balance=0.0,
                                policy={"down_dims": [16, 32, 64],
                                "token_dim": 32, "step_embed_dim": 16})
    train_mod.train(cfg, progress=False)
    """
)


@pytest.mark.slow
def test_two_cpu_processes_killed_and_resumed_end_as_the_uninterrupted_run(tmp_path: Path) -> None:
    from safetensors.torch import load_file

    data = write_demo_file(tmp_path / "demo.h5", n_demos=3, steps=24)
    script = tmp_path / "resumable.py"
    script.write_text(RESUMABLE)
    tests = str(Path(__file__).parent)
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join([tests, os.environ.get("PYTHONPATH", "")]),
    }

    def torchrun(out: str, kill_items: int, resume: bool) -> subprocess.CompletedProcess[str]:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
        cmd += [str(script), str(data), str(tmp_path / out), str(kill_items), "1" if resume else "0"]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)

    assert torchrun("whole", 0, False).returncode == 0
    killed = torchrun("broken", 5 * 4 + 1, False)  # each rank dies making its 6th batch
    assert killed.returncode != 0 and not (tmp_path / "broken" / "done.json").exists()
    state = (tmp_path / "broken" / "checkpoint" / "train_state.json").read_text()
    assert '"step": 3' in state and '"world_size": 2' in state
    resumed = torchrun("broken", 0, True)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    a, b = (load_file(str(tmp_path / run / "policy" / "model.safetensors")) for run in ("whole", "broken"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
