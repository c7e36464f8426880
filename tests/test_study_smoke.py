"""`cmaskill reproduce --budget smoke`: every stage of the study runs for real (simulator, expert,
training, attention, segmentation, skills, rollouts) and the report shows each of them."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from cli.main import run
from cmaskill import study
from cmaskill.study import STAGES
from cmaskill.train import lr_at


@pytest.fixture(scope="module")
def smoke_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The smoke study with the arms after the base trained side by side, as the `cpu` budget does."""
    out = tmp_path_factory.mktemp("study") / "smoke"
    side_by_side = dataclasses.replace(study.BUDGETS["smoke"], concurrent_arms=True)
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(study.BUDGETS, "smoke", side_by_side)
        args = ["reproduce", "--budget", "smoke", "--out", str(out), "--workers", "2", "--device", "cpu"]
        assert run(args) == 0
    return out


def test_every_stage_ran_and_the_report_shows_it(smoke_study: Path) -> None:
    state = json.loads((smoke_study / "study.json").read_text())
    assert set(state["stages"]) == {name for name, _ in STAGES}
    assert state["stages"]["collect"]["summary"]["successful_demos"] == 4
    assert not any(v["reused_output"] for v in state["stages"].values())  # all computed here
    assert all(v["commit"] and v["finished"] for v in state["stages"].values())
    report = (smoke_study / "report.md").read_text()
    for heading in (
        "Closed-loop success",
        "exact McNemar p",
        "The paper's findings, side by side",
        "Where the episodes end",
        "Expert demonstrations",
        "Whole-trajectory policy",
        "Where the policy looks",
        "untrained copy (control)",
        "Unsupervised skill segmentation",
        "Skill policies vs the flat policy (expert labels",
        "Skill policies vs the flat policy (unsupervised labels",
        "Which modalities each skill needs: attention vs measured importance",
        "Untrained control",
    ):
        assert heading in report, heading
    assert "| policy ms/step | episodes/min |" in report
    assert (
        "Seeds: collect env seeds 0-3; training seed 0; rollout env seeds 100000-100001 (seeds that were also demos': none)"
        in report
    )
    for line in report.splitlines():  # every figure the report shows exists
        if line.startswith("!["):
            assert (smoke_study / line.split("](", 1)[1].rstrip(")")).is_file(), line
    # paths in the report and the study record are relative to the study folder (it can be moved)
    assert str(smoke_study) not in report
    assert str(smoke_study) not in (smoke_study / "study.json").read_text()
    assert str(smoke_study) not in (smoke_study / "rollouts" / "flat.json").read_text()
    html = (smoke_study / "report.html").read_text()
    assert "<table>" in html and "<img" in html
    for name in ("flat", "hierarchical_expert", "hierarchical_unsupervised"):
        result = json.loads((smoke_study / "rollouts" / f"{name}.json").read_text())
        assert result["episodes"] == 2 and all(s >= 100_000 for s in result["seeds"])


def test_both_arms_get_the_same_total_budget_from_one_base(smoke_study: Path) -> None:
    """The flat arm is the base trained on to the total; the skills start from the base and share the
    rest, continuing at the learning rate the flat arm's stretched schedule continues at."""
    stages = json.loads((smoke_study / "study.json").read_text())["stages"]
    base, flat = stages["train_base"]["summary"], stages["train_flat"]["summary"]
    assert (base["steps"], flat["steps"]) == (20, 50)
    skills = json.loads((smoke_study / "runs" / "skills_expert" / "skills.json").read_text())
    assert skills["init_steps"] == 20 and skills["total_steps"] == 30
    assert sum(s["steps"] for s in skills["skills"]) == 30
    steps_logged = [
        int(r.split(",")[0])
        for r in (smoke_study / "runs" / "flat" / "metrics.csv").read_text().splitlines()[1:]
    ]
    assert min(steps_logged) <= 20 and max(steps_logged) == 50  # the base's rows, then the continuation
    base_cfg = json.loads((smoke_study / "runs" / "base" / "config.json").read_text())["resolved"]
    assert skills["skill_lr"] == pytest.approx(lr_at(20, base_cfg["lr"], base_cfg["warmup_steps"], 50))


def test_the_arms_trained_side_by_side_one_thread_each(smoke_study: Path) -> None:
    stages = json.loads((smoke_study / "study.json").read_text())["stages"]
    arms = ["train_flat", "train_skills_expert", "train_skills_unsupervised", "train_dropout"]
    for name in arms:
        assert stages[name]["concurrent_with"] == [n for n in arms if n != name]
    for variant in ("expert", "unsupervised"):
        skill_dir = next((smoke_study / "runs" / f"skills_{variant}").glob("skill_0_*"))
        assert json.loads((skill_dir / "config.json").read_text())["train"]["threads"] == 1
        # trained beside the flat arm, compared with it once it was done
        manifest = json.loads((smoke_study / "runs" / f"skills_{variant}" / "skills.json").read_text())
        assert manifest["baseline"] == str(smoke_study / "runs" / "flat") and manifest["comparison"]
    assert json.loads((smoke_study / "runs" / "flat" / "config.json").read_text())["train"]["threads"] == 1
    # the study's wall time counts the group once, by its own clock
    group = {stages[n]["group_wall_s"] for n in arms}
    assert len(group) == 1 and group.pop() >= max(stages[n]["wall_s"] for n in arms)
    total = study._study_wall_s(stages)
    others = sum(v["wall_s"] for n, v in stages.items() if n not in arms)
    assert total == pytest.approx(others + stages["train_flat"]["group_wall_s"])
    assert (
        "ran side by side with train_skills_expert, train_skills_unsupervised, train_dropout"
        in (smoke_study / "report.md").read_text()
    )


def test_resume_skips_finished_stages(smoke_study: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = (smoke_study / "study.json").read_text()
    assert run(["reproduce", "--budget", "smoke", "--out", str(smoke_study), "--resume"]) == 0
    out = capsys.readouterr().out
    assert out.count("done earlier, skipped") == len(STAGES)
    assert json.loads(before)["stages"] == json.loads((smoke_study / "study.json").read_text())["stages"]


def test_an_existing_study_needs_resume(smoke_study: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["reproduce", "--budget", "smoke", "--out", str(smoke_study)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert run(["reproduce", "--budget", "cpu", "--out", str(smoke_study), "--resume"]) == 2


def test_a_study_resumes_only_with_its_own_base_steps(
    smoke_study: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = (smoke_study / "study.json").read_text()
    args = ["reproduce", "--budget", "smoke", "--out", str(smoke_study), "--resume", "--base-steps", "40"]
    assert run(args) == 2
    err = capsys.readouterr().err
    assert "20-step base, not 40" in err and "--base-steps 20" in err and "Traceback" not in err
    assert (smoke_study / "study.json").read_text() == before


def test_base_steps_sets_both_arms(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sized = study.Study(study.StudyConfig(budget="smoke", base_steps=40), tmp_path, {})
    assert (sized.base_steps(), sized.total_steps()) == (40, 60)
    assert run(["reproduce", "--budget", "smoke", "--base-steps", "5", "--out", str(tmp_path / "x")]) == 2
    assert "at least 12" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_unknown_budget_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["reproduce", "--budget", "huge", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "smoke, cpu, paper" in err and "Traceback" not in err


def test_a_stage_whose_output_is_complete_is_marked_reused(
    smoke_study: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A study folder with a finished baseline in it (a resumed study, or outputs copied in) re-reads
    that output; the report must not pass the re-read's seconds off as the training's."""
    state_file = smoke_study / "study.json"
    state = json.loads(state_file.read_text())
    trained = state["stages"].pop("train_base")
    state_file.write_text(json.dumps(state))
    assert run(["reproduce", "--budget", "smoke", "--out", str(smoke_study), "--resume"]) == 0
    redo = json.loads(state_file.read_text())["stages"]["train_base"]
    assert redo["reused_output"] is True
    assert redo["output_wall_s"] == pytest.approx(trained["summary"]["wall_s"])
    assert redo["summary"] == trained["summary"]
    assert "output found complete and reused" in (smoke_study / "report.md").read_text()


def test_copy_report_brings_everything_the_report_points_to(smoke_study: Path, tmp_path: Path) -> None:
    dest = tmp_path / "docs" / "study"
    report = study.copy_report(smoke_study, dest)
    for line in report.read_text().splitlines():
        if line.startswith("!["):
            assert (dest / line.split("](", 1)[1].rstrip(")")).is_file(), line
    assert (
        json.loads((dest / "study.json").read_text())["stages"]
        == json.loads((smoke_study / "study.json").read_text())["stages"]
    )
    names = sorted(p.name for p in (dest / "rollouts").glob("*.json"))
    assert names == sorted(p.name for p in (smoke_study / "rollouts").glob("*.json")) and names
    flat = json.loads((dest / "rollouts" / "flat.json").read_text())
    assert str(smoke_study) not in json.dumps(flat)  # the policy paths are the study folder's
    assert flat["episodes"] == json.loads((smoke_study / "rollouts" / "flat.json").read_text())["episodes"]
