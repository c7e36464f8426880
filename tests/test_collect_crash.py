"""A real `collect` process killed with SIGKILL (or stopped with Ctrl-C) leaves a readable file with every
finished demo intact, and `--resume` completes it to exactly the file an uninterrupted run writes."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
from fakes import FAKE_SOURCE, fake_episode

from cmaskill.data import schema
from cmaskill.data.collect import CollectConfig, collect
from cmaskill.data.info import describe, diff_files
from cmaskill.data.writer import tmp_path_for
from cmaskill.errors import UserError

OPTIONS = {"fake_steps": 60, "fake_fail_every": 5}
SIZE = 64
N = 40


def _cfg(out: Path, n: int = N, **kw: object) -> CollectConfig:
    return CollectConfig(n=n, out=str(out), workers=1, image_size=SIZE, env_options=dict(OPTIONS), **kw)  # type: ignore[arg-type]


CHILD = f"""
import sys
import signal
signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C as in a terminal, even when the tests run as a background job (which ignores SIGINT)
sys.path.insert(0, {str(Path(__file__).parent)!r})
from cmaskill.data.collect import CollectConfig, collect
from fakes import FAKE_SOURCE
collect(CollectConfig(n={N}, out=sys.argv[1], workers=int(sys.argv[2]), image_size={SIZE},
                      env_options={OPTIONS!r}), progress=False, source=FAKE_SOURCE)
"""


def _start_and_kill(
    out: Path,
    delay: float,
    workers: int = 1,
    sig: int = signal.SIGKILL,
    while_running: Callable[[], None] | None = None,
) -> int:
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(out), str(workers)], cwd=Path(__file__).parents[1]
    )
    deadline = time.monotonic() + 30
    while not out.exists():  # the file appears at its path with its first committed demo
        assert proc.poll() is None, "collect exited before writing a demo"
        assert time.monotonic() < deadline
        time.sleep(0.01)
    time.sleep(delay)
    if while_running is not None:
        while_running()
    assert proc.poll() is None, "collect finished before the kill; make the run longer"
    os.kill(proc.pid, sig)
    return proc.wait(timeout=30)


def _check_intact(out: Path) -> int:
    """Every demo in the file equals the episode its seed produces; totals and masks agree."""
    with h5py.File(out, "r") as f:  # a plain open: no h5clear, no special flags
        data = f[schema.DATA]
        demos = schema.sorted_demo_names(data.keys())
        assert demos == [schema.demo_name(i) for i in range(len(demos))]
        total = 0
        for d in demos:
            g = data[d]
            ep = fake_episode(int(g.attrs[schema.DEMO_SEED]), {"image_size": SIZE, **OPTIONS}, {})
            np.testing.assert_array_equal(g["obs/front_rgb"][()], ep.obs["front_rgb"])
            np.testing.assert_array_equal(g[schema.ACTIONS][()], ep.actions)
            total += int(g.attrs[schema.NUM_SAMPLES])
        assert int(data.attrs[schema.TOTAL]) == total
        in_masks = [m.decode() for k in f[schema.MASK] for m in f[schema.MASK][k][()]]
        assert sorted(in_masks) == sorted(demos)
    return len(demos)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "whole.h5"
    assert collect(_cfg(out), progress=False, source=FAKE_SOURCE)["complete"]
    return out


def test_sigkill_mid_run_then_resume_equals_uninterrupted(tmp_path: Path, reference: Path) -> None:
    out = tmp_path / "killed.h5"

    def refused_while_open() -> None:  # a live file is locked: no reader sees a half-written commit
        with pytest.raises(UserError, match="open for writing in another process"):
            describe(out)
        with pytest.raises(UserError, match="open for writing in another process"):
            collect(_cfg(out, resume=True), progress=False, source=FAKE_SOURCE)

    assert _start_and_kill(out, delay=0.3, while_running=refused_while_open) == -signal.SIGKILL
    kept = _check_intact(out)
    assert 1 <= kept < N
    summary = collect(_cfg(out, resume=True), progress=False, source=FAKE_SOURCE)
    assert summary["complete"] and summary["new_demos"] == N - kept
    assert diff_files(reference, out) == []
    assert not tmp_path_for(out).exists()


def test_sigkill_at_random_moments_never_breaks_the_file(tmp_path: Path) -> None:
    rng = random.Random(7)
    for trial in range(3):
        out = tmp_path / f"k{trial}.h5"
        _start_and_kill(out, delay=rng.uniform(0.0, 0.5))
        assert _check_intact(out) >= 1


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_sigterm_stops_cleanly_and_keeps_demos(tmp_path: Path, sig: int) -> None:
    out = tmp_path / "int.h5"
    code = _start_and_kill(out, delay=0.3, workers=2 if sig == signal.SIGINT else 1, sig=sig)
    assert code == 0  # handled: collect returned its summary, the process was not killed by the signal
    assert _check_intact(out) >= 1
    assert not tmp_path_for(out).exists()


@pytest.mark.slow
def test_sigkill_stress(tmp_path: Path, reference: Path) -> None:
    rng = random.Random(11)
    for trial in range(20):
        out = tmp_path / f"s{trial}.h5"
        _start_and_kill(out, delay=rng.uniform(0.0, 1.0), workers=rng.choice([1, 2]))
        _check_intact(out)
        if trial % 5 == 0:
            collect(_cfg(out, resume=True), progress=False, source=FAKE_SOURCE)
            assert diff_files(reference, out) == []
