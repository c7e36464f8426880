"""``rollout --mask``: a flat policy and the skills of a hierarchy run with modalities masked; the mask
is recorded in the result; bad masks are one line with exit status 2."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from test_skills_e2e import TINY as SKILL_OPTIONS
from test_skills_plan import make_demo_file
from test_train_fakes import tiny_run

from cli.main import run
from cmaskill.checkpoint_policy import checkpoint_env_kwargs
from cmaskill.episodes import describe_policy_spec, make_policy, parse_mask
from cmaskill.errors import UserError
from cmaskill.rollout import PolicySpec, evaluate, policy_spec_from_arg
from cmaskill.skills.hierarchical import hierarchical_env_kwargs
from cmaskill.skills.selector import SelectorConfig
from cmaskill.skills.train_skills import TrainSkillsConfig, train_skills
from cmaskill_sim import names

MODS = (names.WRIST_RGB, names.PROPRIO, names.TACTILE)


@pytest.fixture(scope="module")
def dropout_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_run(tmp_path_factory.mktemp("drop"), MODS, 0.25, steps=2)


@pytest.fixture(scope="module")
def plain_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_run(tmp_path_factory.mktemp("plain"), MODS, 0.0, steps=2)


def test_parse_mask_reads_the_flat_and_the_per_skill_forms() -> None:
    assert parse_mask(None) is None and parse_mask(" ") is None
    assert parse_mask("front_rgb, tactile") == ["front_rgb", "tactile"]
    assert parse_mask("insert:front_rgb,wrist_rgb;screw:tactile;") == {
        "insert": ["front_rgb", "wrist_rgb"],
        "screw": ["tactile"],
    }
    for bad in ("insert:", "insert:tactile;insert:proprio", ":tactile", ",", "insert"):
        if bad == "insert":  # a plain list: the policy's check refuses the unknown modality
            assert parse_mask(bad) == ["insert"]
            continue
        with pytest.raises(UserError, match="--mask"):
            parse_mask(bad)


def test_a_masked_flat_policy_skips_its_masked_camera(dropout_run: Path) -> None:
    spec = policy_spec_from_arg(str(dropout_run), mask="wrist_rgb")
    assert spec.options["mask"] == ["wrist_rgb"]
    assert make_policy(spec).mask == (names.WRIST_RGB,)
    assert checkpoint_env_kwargs(spec)["cameras"] == ()  # its only camera is masked: not rendered
    assert checkpoint_env_kwargs(PolicySpec(kind="checkpoint", path=str(dropout_run)))["cameras"] == (
        names.WRIST_RGB,
    )


def test_rollout_with_a_mask_records_it(
    dropout_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r.json"
    args = ["rollout", "--policy", str(dropout_run), "--episodes", "1", "--no-progress", "--json", str(out)]
    assert run([*args, "--env-options", '{"max_steps": 3}', "--mask", "tactile,wrist_rgb"]) == 0
    result = json.loads(out.read_text())
    assert result["mask"] == [names.WRIST_RGB, names.TACTILE]  # canonical order
    assert result["settings"]["policy"]["options"]["mask"] == ["tactile", "wrist_rgb"]
    assert result["settings"]["env_kwargs"]["cameras"] == []
    assert result["per_episode"][0]["steps"] == 3


@pytest.mark.parametrize(
    ("mask", "match"),
    [
        ("sonar", "cannot mask \\['sonar'\\]"),
        ("wrist_rgb,proprio,tactile", "every modality"),
        ("insert:tactile", "--hierarchical"),
    ],
)
def test_bad_flat_masks_are_one_line(
    dropout_run: Path, mask: str, match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run(["rollout", "--policy", str(dropout_run), "--episodes", "1", "--mask", mask]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err
    assert re.search(match, err), err


def test_masking_a_policy_trained_without_dropout_names_the_option(
    plain_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run(["rollout", "--policy", str(plain_run), "--episodes", "1", "--mask", "tactile"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "--modality-dropout" in err and "\n" not in err


def test_a_mask_for_the_expert_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["rollout", "--policy", "expert", "--episodes", "1", "--mask", "tactile"]) == 2
    assert "not 'expert'" in capsys.readouterr().err


@pytest.fixture(scope="module")
def dropout_skills(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("skills")
    data = make_demo_file(root / "demos.h5", n=8)
    cfg = TrainSkillsConfig(
        data=data,
        out=str(root / "skills"),
        total_steps=12,
        device="cpu",
        train_options={**SKILL_OPTIONS, "modality_dropout": 0.25},
        selector=SelectorConfig(epochs=2, hidden=(16,), batch_size=32),
    )
    train_skills(cfg, progress=False)
    return root / "skills"


def test_a_per_skill_mask_masks_only_that_skill(dropout_skills: Path) -> None:
    spec = policy_spec_from_arg(str(dropout_skills), hierarchical=True, mask="insert:tactile")
    h = make_policy(spec)
    masks = dict(zip(h.skill_names, (p.mask for p in h.policies), strict=True))
    assert masks.pop("insert") == (names.TACTILE,) and set(masks.values()) == {()}
    res = evaluate(spec, episodes=1, seed=100, progress=False, env_factory="test_skills_e2e:FakeOneLegEnv")
    assert res["per_episode"][0]["steps"] == 20
    assert describe_policy_spec(spec)["mask"] == {"insert": [names.TACTILE]}  # what the JSON records
    everywhere = make_policy(policy_spec_from_arg(str(dropout_skills), hierarchical=True, mask="proprio"))
    assert all(p.mask == (names.PROPRIO,) for p in everywhere.policies)
    # the selector reads proprio and tactile, so both stay in the env whatever the skills mask
    assert hierarchical_env_kwargs(spec)["tactile"] is True


@pytest.mark.parametrize(
    ("mask", "match"),
    [
        ("carry:tactile", "skills \\['carry'\\]"),
        ("insert:proprio,tactile", "skill insert: cannot mask every modality"),
        ("screw:front_rgb", "skill screw: cannot mask \\['front_rgb'\\]"),
    ],
)
def test_bad_per_skill_masks_are_refused_up_front(dropout_skills: Path, mask: str, match: str) -> None:
    with pytest.raises(UserError, match=match):
        policy_spec_from_arg(str(dropout_skills), hierarchical=True, mask=mask)
