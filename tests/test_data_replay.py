"""`replay`: restoring recorded states renders the demo; replaying its actions reproduces it (real env)."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest

from cli.main import run
from cmaskill.data import schema
from cmaskill.data.collect import record_episode
from cmaskill.data.replay import ReplayConfig, replay
from cmaskill.data.writer import DemoWriter
from cmaskill_sim import names
from cmaskill_sim.errors import UserError

ENV_KW = {"image_size": 32, "max_steps": 14, "randomness": "low"}


class _Wiggle:
    """A stand-in expert: circles the end effector near its start, closing the gripper half-way."""

    def reset(self) -> None:
        self.start: np.ndarray | None = None
        self.t = 0
        self.primitive: str | None = None

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.start is None:
            self.start = obs[names.PROPRIO].copy()
        self.t += 1
        pos = self.start[:3] + 0.03 * np.array(
            [np.sin(self.t / 3), np.cos(self.t / 3) - 1, -0.5 * min(self.t, 6) / 6]
        )
        grip = 0.06 if self.t < 7 else 0.0
        self.primitive = names.PRIMITIVES[min(self.t // 3, len(names.PRIMITIVES) - 1)]
        return np.concatenate([pos, self.start[3:9], [grip]]).astype(np.float32)


@pytest.fixture(scope="module")
def sim_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from cmaskill_sim.env import OneLegEnv

    path = tmp_path_factory.mktemp("replay") / "sim.h5"
    env = OneLegEnv(**ENV_KW)
    try:
        ep = record_episode(env, _Wiggle(), seed=5)
    finally:
        env.close()
    env_args = {"env_name": names.ENV_ID, "collection": {"env_kwargs": ENV_KW}}
    with DemoWriter.create(path, env_args, {"seed": 0}) as w:
        w.append(ep, attempt=5)
    return path


def test_recorded_episode_has_the_contract_shapes(sim_file: Path) -> None:
    import h5py

    with h5py.File(sim_file, "r") as f:
        g = f["data/demo_0"]
        n = int(g.attrs[schema.NUM_SAMPLES])
        assert n == ENV_KW["max_steps"]  # truncated at max_steps
        assert g["obs/front_rgb"].shape == (n, 32, 32, 3)
        assert g["obs/tactile"].shape == (n, names.TACTILE_DIM)
        assert g[schema.STATES].ndim == 2 and g[schema.STATES].dtype == np.float64
        assert g[schema.PRIMITIVE][0] == 0 and g[schema.PRIMITIVE][-1] == 4


def test_replay_renders_states_and_reproduces_actions(sim_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "demo0.mp4"
    rep = replay(ReplayConfig(str(sim_file), demo=0, out=str(out)))
    assert rep["frames"] == ENV_KW["max_steps"] and out.stat().st_size > 0
    assert len(imageio.mimread(out)) == ENV_KW["max_steps"]
    assert rep["state_restore_max_abs"] < 1e-6
    seed = rep["from_seed"]  # deterministic sim: the same seed and actions give the same trajectory
    assert seed["ee_pos_max_err_m"] == 0.0 and seed["parts_pos_max_err_m"] == 0.0
    assert seed["steps_replayed"] == ENV_KW["max_steps"]
    assert rep["from_state"]["ee_pos_max_err_m"] < 1e-3


def test_replay_recorded_frames_needs_no_sim(sim_file: Path, tmp_path: Path) -> None:
    rep = replay(
        ReplayConfig(
            str(sim_file), demo="demo_0", out=str(tmp_path / "r.mp4"), frames="recorded", check_actions=False
        )
    )
    assert rep["frames"] == ENV_KW["max_steps"] and "from_seed" not in rep


def test_replay_bad_input(sim_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(UserError, match="demo_7"):
        replay(ReplayConfig(str(sim_file), demo=7, out=None))
    with pytest.raises(UserError, match="frames"):
        ReplayConfig(str(sim_file), frames="webcam")
    assert run(["replay", str(sim_file), "--demo", "9", "--out", str(tmp_path / "x.mp4")]) == 2
    assert "demo_9" in capsys.readouterr().err
