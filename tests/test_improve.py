"""`cmaskill improve`: rounds of a policy's own successful rollouts added to its demos and the policy
fine-tuned on them, for real (simulator, tiny networks, a few training steps).

Tiny untrained networks never assemble, so the tests that need successful rollouts let the scripted
expert drive them (``policy_demos._policy`` replaced): everything else (the episode source, the
labels, the merge, the fine-tuning of the real run, the state file, resume) runs as it does for a
learned policy. One test rolls out the real tiny network (it fails: nothing is added)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from cli.main import run
from cmaskill.data import schema
from cmaskill.data.collect import CollectConfig, collect
from cmaskill.data.info import describe
from cmaskill.episodes import IMPROVE_SEED_BASE, UNSEEN_SEED_BASE, ExpertPolicy, policy_training_seeds
from cmaskill.improve import policy_demos
from cmaskill.improve.rounds import STATE_FILE, ImproveConfig
from cmaskill.rollout import policy_spec_from_arg
from cmaskill.skills.selector import SelectorConfig
from cmaskill.skills.train_skills import TrainSkillsConfig, train_skills
from cmaskill.train import TrainConfig, train
from cmaskill_sim import names

ROOT = Path(__file__).resolve().parents[1]
# the study's smoke networks, sampling one chunk per plan with 2 DDIM steps (cheap closed-loop steps)
TINY = {"down_dims": [16, 32, 64], "token_dim": 32, "conv_width": 8, "step_embed_dim": 16}
TINY |= {"plan_samples": 1, "num_inference_steps": 2}
TRAIN = {"batch_size": 8, "val_items": 16, "mse_items": 4, "eval_every": 0, "threads": 1, "device": "cpu"}
ROUND_KEYS = {"round", "seeds", "rollouts", "successes", "demos_added", "steps", "wall_s"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two expert demos at 32 px (episodes of at most 260 steps) and a flat run of 8 steps on them."""
    root = tmp_path_factory.mktemp("improve")
    data = root / "demos.h5"
    # episodes of 260 steps at most: the expert needs ~210-230, and the real network's rollout is short
    collect(CollectConfig(n=2, out=str(data), image_size=32, workers=1, max_steps=260), progress=False)
    train(TrainConfig(data=str(data), steps=8, policy=TINY, out=str(root / "run"), **TRAIN), progress=False)
    return {"root": root, "data": data, "run": root / "run"}


@pytest.fixture
def expert_rollouts(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(policy_demos, "_policy", lambda settings: ExpertPolicy())


def _digests(*paths: Path) -> dict[str, str]:
    """sha256 of every file under ``paths`` (files or folders)."""
    out = {}
    for p in paths:
        for f in [p] if p.is_file() else sorted(x for x in p.rglob("*") if x.is_file()):
            out[str(f)] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def _improve(tiny: dict[str, Path], out: Path, *extra: str, policy: Path | None = None) -> int:
    return run(
        [
            "improve",
            "--policy",
            str(policy or tiny["run"]),
            "--data",
            str(tiny["data"]),
            "--out",
            str(out),
            "--episodes",
            "2",
            "--steps",
            "2",
            "--workers",
            "1",
            "--device",
            "cpu",
            "--no-progress",
            *extra,
        ]
    )


def test_a_round_adds_the_policys_successful_episodes_as_marked_demos(
    tiny: dict[str, Path], expert_rollouts: None, tmp_path: Path
) -> None:
    before = _digests(tiny["data"], tiny["run"])
    out = tmp_path / "imp"
    assert _improve(tiny, out) == 0
    assert _digests(tiny["data"], tiny["run"]) == before  # no input rewritten
    state = json.loads((out / STATE_FILE).read_text())
    (rec,) = state["rounds"]
    assert ROUND_KEYS <= set(rec)
    assert rec["round"] == 1 and rec["seeds"] == [IMPROVE_SEED_BASE, IMPROVE_SEED_BASE + 1]
    assert (rec["rollouts"], rec["successes"], rec["demos_added"], rec["steps"]) == (2, 2, 2, 2)

    merged = out / rec["data"]
    desc = describe(merged)
    assert desc["demos"] == 4 and desc["sources"] == {"expert": 2, "policy": 2}
    assert desc["warnings"] == [] and desc["masks"]["valid"] == 1  # the validation demo is the input's
    with h5py.File(merged, "r") as f:
        for d in ("demo_2", "demo_3"):
            grp = f["data"][d]
            assert grp.attrs[schema.DEMO_SOURCE] == "policy"
            assert set(grp[schema.OBS]) == set(schema.OBS_KEYS)  # every key of the demo file, cameras live
            assert grp[schema.OBS][names.FRONT_RGB].shape[1:] == (32, 32, 3)
            assert not grp[schema.DELIBERATE][()].any()
            labels = grp[schema.PRIMITIVE][()]
            assert labels[0] == 0 and labels[-1] == names.PRIMITIVES.index("screw")
            assert np.all(np.diff(labels) >= 0)  # the six primitives in order
            info = json.loads(grp.attrs["info"])
            assert info["policy"]["label_agreement"] > 0.98  # the rule against the expert's own labels
        assert {int(f["data"][d].attrs[schema.DEMO_SEED]) for d in ("demo_2", "demo_3")} == set(
            range(IMPROVE_SEED_BASE, IMPROVE_SEED_BASE + 2)
        )
    # the fine-tuned run: trained on the merged file from the input run's weights, 2 steps
    run_doc = json.loads((out / rec["policy"] / "config.json").read_text())
    assert run_doc["train"]["data"] == str(merged) and run_doc["train"]["init_from"] == str(tiny["run"])
    assert run_doc["resolved"]["steps"] == 2
    seeds = policy_training_seeds(policy_spec_from_arg(str(out / rec["policy"])))
    assert seeds == {0, 1, IMPROVE_SEED_BASE, IMPROVE_SEED_BASE + 1}


def test_round_seeds_never_overlap_the_evaluation_range() -> None:
    evaluation = range(UNSEEN_SEED_BASE, IMPROVE_SEED_BASE)
    for episodes in (1, 7, 100, 5000):
        cfg = ImproveConfig(policy="p", data="d", out="o", episodes=episodes)
        blocks = [cfg.round_seeds(r) for r in range(1, 60)]
        assert all(b.start >= evaluation.stop for b in blocks)
        assert all(a.stop == b.start for a, b in zip(blocks, blocks[1:], strict=False))  # disjoint, no gap
        assert all(len(b) == episodes for b in blocks)


def test_a_failing_policy_adds_nothing(tiny: dict[str, Path], tmp_path: Path) -> None:
    """The real tiny network rolled out (one episode, it does not assemble): the round records it and
    writes neither a training file nor a policy; the next round would start from the inputs."""
    out = tmp_path / "imp"
    assert _improve(tiny, out, "--episodes", "1") == 0
    (rec,) = json.loads((out / STATE_FILE).read_text())["rounds"]
    assert (rec["rollouts"], rec["successes"], rec["demos_added"], rec["steps"]) == (1, 0, 0, 0)
    assert rec["data"] is None and rec["policy"] is None
    assert not (out / "round_1" / "train.h5").exists()


CHILD = f"""
import sys
import signal
signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C as in a terminal, even when the tests run as a background job (which ignores SIGINT)
sys.path.insert(0, {str(ROOT)!r})
from cli.main import run
from cmaskill.episodes import ExpertPolicy
from cmaskill.improve import policy_demos
policy_demos._policy = lambda settings: ExpertPolicy()  # rollouts that succeed (see the module doc)
sys.exit(run(sys.argv[1:]))
"""


def test_resume_after_sigkill_continues_without_redoing_a_round(
    tiny: dict[str, Path], expert_rollouts: None, tmp_path: Path
) -> None:
    out = tmp_path / "imp"
    args = ["improve", "--policy", str(tiny["run"]), "--data", str(tiny["data"]), "--out", str(out)]
    args += ["--episodes", "1", "--steps", "2", "--workers", "1", "--device", "cpu", "--rounds", "2"]
    proc = subprocess.Popen([sys.executable, "-c", CHILD, *args, "--no-progress"], cwd=ROOT)
    state_file = out / STATE_FILE
    deadline = time.monotonic() + 300
    try:
        while not (state_file.is_file() and json.loads(state_file.read_text())["rounds"]):
            assert proc.poll() is None, "improve exited before finishing round 1"
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(1.0)  # into round 2 (its rollout or its fine-tuning)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    first = json.loads(state_file.read_text())["rounds"]
    assert len(first) == 1  # killed inside round 2
    round_1 = _digests(out / "round_1")
    assert _improve(tiny, out, "--episodes", "1", "--rounds", "2", "--resume") == 0
    rounds = json.loads(state_file.read_text())["rounds"]
    assert [r["round"] for r in rounds] == [1, 2] and rounds[0] == first[0]
    assert rounds[1]["resumed"] and not rounds[0]["resumed"]
    assert rounds[1]["seeds"] == [IMPROVE_SEED_BASE + 1, IMPROVE_SEED_BASE + 1]
    assert _digests(out / "round_1") == round_1  # the previous round's files untouched
    assert describe(out / rounds[1]["data"])["sources"] == {"expert": 2, "policy": 2}
    # everything done: a further resume runs nothing
    assert _improve(tiny, out, "--episodes", "1", "--rounds", "2", "--resume") == 0
    assert json.loads(state_file.read_text())["rounds"] == rounds


def test_ctrl_c_stops_with_a_line_and_resume_finishes_the_round(
    tiny: dict[str, Path], expert_rollouts: None, tmp_path: Path
) -> None:
    out = tmp_path / "imp"
    args = ["improve", "--policy", str(tiny["run"]), "--data", str(tiny["data"]), "--out", str(out)]
    args += ["--episodes", "2", "--steps", "2", "--workers", "1", "--device", "cpu", "--no-progress"]
    proc = subprocess.Popen([sys.executable, "-c", CHILD, *args], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "round_1").is_dir():  # the round has begun
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "--resume" in err and "Traceback" not in err, err
    assert json.loads((out / STATE_FILE).read_text())["rounds"] == []
    assert _improve(tiny, out, "--resume") == 0
    (rec,) = json.loads((out / STATE_FILE).read_text())["rounds"]
    assert rec["resumed"] and rec["successes"] == 2 and rec["demos_added"] == 2


def test_a_hierarchy_fine_tunes_every_skill_and_its_selector(
    tiny: dict[str, Path], expert_rollouts: None, tmp_path: Path
) -> None:
    skills = tmp_path / "skills"
    train_skills(
        TrainSkillsConfig(
            data=str(tiny["data"]),
            init_from=str(tiny["run"]),
            total_steps=6,
            out=str(skills),
            batch_size=8,
            device="cpu",
            train_options={
                **{k: v for k, v in TRAIN.items() if k not in ("batch_size", "device")},
                "policy": TINY,
            },
            selector=SelectorConfig(epochs=2),
        ),
        progress=False,
    )
    out = tmp_path / "imp"
    assert _improve(tiny, out, "--steps", "6", policy=skills) == 0
    (rec,) = json.loads((out / STATE_FILE).read_text())["rounds"]
    assert rec["unit_steps"] == [1] * 6 and rec["steps"] == 6
    new = out / rec["policy"]
    manifest = json.loads((new / "skills.json").read_text())
    assert manifest["complete"] and manifest["data"] == str(out / rec["data"])
    assert [s["steps"] for s in manifest["skills"]] == [1] * 6
    for s in manifest["skills"]:
        doc = json.loads((new / s["dir"] / "config.json").read_text())
        assert doc["train"]["init_from"] == str(skills / s["dir"]) and doc["train"]["label_subset"] == [
            s["index"]
        ]
    assert (
        manifest["selector_metrics"]["train_frames"]
        > json.loads((skills / "selector" / "selector.json").read_text())["metrics"]["train_frames"]
    )  # the selector saw the added demos
    spec = policy_spec_from_arg(str(new), hierarchical=True)
    assert IMPROVE_SEED_BASE in policy_training_seeds(spec)


def _one_line_error(capsys: pytest.CaptureFixture[str], *words: str) -> None:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    for w in words:
        assert w in err, err


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (("--rounds", "0"), ("--rounds",)),
        (("--episodes", "0"), ("--episodes",)),
        (("--steps", "0"), ("--steps",)),
        (("--seed-base", str(UNSEEN_SEED_BASE)), ("evaluation seeds",)),
    ],
)
def test_bad_numbers_are_one_line_and_change_nothing(
    tiny: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    extra: tuple[str, ...],
    words: tuple[str, ...],
) -> None:
    before = _digests(tiny["data"], tiny["run"])
    assert _improve(tiny, tmp_path / "imp", *extra) == 2
    _one_line_error(capsys, *words)
    assert not (tmp_path / "imp").exists() and _digests(tiny["data"], tiny["run"]) == before


def test_a_policy_that_is_not_a_run_dir_is_one_line(
    tiny: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "empty").mkdir()
    for policy, words in (
        (tmp_path / "missing", ("is not a run dir",)),
        (tmp_path / "empty", ("not a finished `cmaskill train` run dir",)),
        (tiny["run"] / "policy", ("give its parent",)),
        (tiny["data"], ("is not a run dir",)),
    ):
        assert _improve(tiny, tmp_path / "imp", policy=policy) == 2
        _one_line_error(capsys, *words)
        assert not (tmp_path / "imp").exists()


def test_a_data_file_of_other_env_settings_is_one_line(
    tiny: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    other = tmp_path / "other.h5"
    other.write_bytes(tiny["data"].read_bytes())
    with h5py.File(other, "a") as f:  # the same demos, recorded as if at 48 px
        env_args = json.loads(f["data"].attrs[schema.ENV_ARGS])
        env_args["env_kwargs"]["image_size"] = 48
        f["data"].attrs[schema.ENV_ARGS] = json.dumps(env_args)
    before = _digests(other, tiny["run"])
    code = run(
        ["improve", "--policy", str(tiny["run"]), "--data", str(other), "--out", str(tmp_path / "imp")]
    )
    assert code == 2
    _one_line_error(capsys, "other env settings", "image_size")
    assert not (tmp_path / "imp").exists() and _digests(other, tiny["run"]) == before


def test_an_out_that_holds_another_run_is_one_line(
    tiny: dict[str, Path], expert_rollouts: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "notes.txt").write_text("mine")
    before = _digests(stray, tiny["run"], tiny["data"])
    for out, extra, words in (
        (stray, (), ("no improve.json",)),
        (stray, ("--resume",), ("no improve.json",)),
        (tiny["run"], (), ("holds an input",)),
        (tiny["root"], (), ("holds an input",)),
    ):
        assert _improve(tiny, out, *extra) == 2
        _one_line_error(capsys, *words)
    assert _digests(stray, tiny["run"], tiny["data"]) == before
    # an improve run: continued only with --resume and its own settings
    out = tmp_path / "imp"
    (out / "round_1").mkdir(parents=True)
    state = {"format": 1, "config": {"episodes": 99}, "rounds": []}
    (out / STATE_FILE).write_text(json.dumps(state))
    snapshot = _digests(out)
    assert _improve(tiny, out) == 2
    _one_line_error(capsys, "--resume")
    assert _improve(tiny, out, "--resume") == 2
    _one_line_error(capsys, "another improve run", "episodes")
    assert _digests(out) == snapshot
