"""The runner's "checkpoint" kind: a tiny trained policy rolls out in the real env; bad input is one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_train_fakes import write_demo_file

from cli.main import run
from cmaskill.checkpoint_policy import checkpoint_env_kwargs, training_seeds
from cmaskill.rollout import PolicySpec, evaluate
from cmaskill.train import TrainConfig, train
from cmaskill_sim import names

TINY = {"down_dims": [16, 32, 64], "token_dim": 32, "conv_width": 8, "step_embed_dim": 16}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ckpt")
    data = write_demo_file(root / "demo.h5", modalities=(names.WRIST_RGB, names.PROPRIO, names.TACTILE))
    out = root / "run"
    train(
        TrainConfig(
            data=str(data),
            modalities=(names.WRIST_RGB, names.PROPRIO, names.TACTILE),
            out=str(out),
            steps=2,
            batch_size=4,
            eval_every=0,
            policy=TINY,
        ),
        progress=False,
    )
    return out


def test_checkpoint_env_kwargs_render_only_the_cameras_it_reads(tiny_run: Path) -> None:
    kwargs = checkpoint_env_kwargs(PolicySpec(kind="checkpoint", path=str(tiny_run)))
    assert kwargs["cameras"] == (names.WRIST_RGB,)
    assert kwargs["tactile"] is True
    assert kwargs["image_size"] == 24  # the size the fake data were recorded at


def test_tiny_checkpoint_rolls_out(tiny_run: Path) -> None:
    spec = PolicySpec(kind="checkpoint", path=str(tiny_run))
    result = evaluate(spec, episodes=2, seed=500, workers=1, env_overrides={"max_steps": 6}, progress=False)
    assert result["episodes"] == 2 and result["seeds"] == [500, 501]
    assert [ep["steps"] for ep in result["per_episode"]] == [6, 6]  # truncated at max_steps
    assert result["success_rate"] == 0.0
    assert set(result["stage_reached"]) == set(names.STAGES)
    json.dumps(result)  # JSON-able


def test_sampler_options_are_honoured_at_load(tiny_run: Path) -> None:
    from cmaskill.episodes import make_policy

    spec = PolicySpec(kind="checkpoint", path=str(tiny_run), options={"n_action_steps": 3})
    policy = make_policy(spec)
    assert policy.config.n_action_steps == 3 and policy.config.num_inference_steps == 10
    obs = {
        names.WRIST_RGB: np.zeros((24, 24, 3), np.uint8),
        names.PROPRIO: np.zeros(names.PROPRIO_DIM, np.float32),
        names.TACTILE: np.zeros(names.TACTILE_DIM, np.float32),
    }
    policy.select_action(obs)
    assert len(policy._action_queue) == 2  # planned 3, executed 1: re-plans every 3 steps


def test_rollout_reports_the_sampler_it_ran(
    tiny_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r.json"
    args = ["rollout", "--policy", str(tiny_run), "--episodes", "1", "--no-progress", "--json", str(out)]
    assert run([*args, "--env-options", '{"max_steps": 3}', "--plan-samples", "2"]) == 0
    assert "10 DDIM steps, 8 actions and 2 draws per plan" in capsys.readouterr().out
    sampler = json.loads(out.read_text())["sampler"]
    assert sampler == {"num_inference_steps": 10, "n_action_steps": 8, "plan_samples": 2}
    assert run([*args, "--env-options", '{"max_steps": 3}']) == 0  # the cpu preset's own setting
    assert json.loads(out.read_text())["sampler"]["plan_samples"] == 8


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--action-steps", "40"], "exceeds horizon"),
        (["--inference-steps", "0"], "must be >= 1"),
        (["--plan-samples", "0"], "plan_samples=0 must be >= 1"),
    ],
)
def test_rollout_with_bad_sampler_settings(
    tiny_run: Path, args: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code = run(["rollout", "--policy", str(tiny_run), "--episodes", "1", "--no-progress", *args])
    err = capsys.readouterr().err
    assert code == 2 and needle in err and "Traceback" not in err


def test_sampler_settings_are_refused_for_the_expert(capsys: pytest.CaptureFixture[str]) -> None:
    code = run(["rollout", "--policy", "expert", "--episodes", "1", "--no-progress", "--action-steps", "4"])
    assert code == 2 and "learned policies" in capsys.readouterr().err


def test_training_seeds_unknown_without_collect_settings(tiny_run: Path) -> None:
    # the fake file has no collection settings, so the training seeds cannot be known
    assert training_seeds(tiny_run) is None


def test_rollout_of_a_path_that_is_no_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = run(["rollout", "--policy", str(tmp_path), "--episodes", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2
    assert "not a policy checkpoint" in err and "Traceback" not in err


def test_rollout_of_a_checkpoint_whose_env_lacks_a_modality(
    tiny_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # same checkpoint, but its recorded env settings say tactile was off: the env cannot provide it
    bad = tmp_path / "bad"
    policy_dir = bad / "policy"
    policy_dir.mkdir(parents=True)
    src = tiny_run / "policy"
    doc = json.loads((src / "config.json").read_text())
    doc["metadata"]["env_args"]["env_kwargs"]["tactile"] = False
    (policy_dir / "config.json").write_text(json.dumps(doc))
    (policy_dir / "model.safetensors").write_bytes((src / "model.safetensors").read_bytes())
    code = run(["rollout", "--policy", str(bad), "--episodes", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "tactile" in err
