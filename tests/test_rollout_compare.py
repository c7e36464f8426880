"""`cmaskill compare`: paired comparison of rollout results on the same seeds."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cli.main import run
from cmaskill.rollout_compare import compare, load_group, mcnemar_exact


def _result(path: Path, successes: dict[int, bool], randomness: str = "low", policy: str = "runs/x") -> Path:
    """A rollout JSON as `rollout --json` writes it, with only the fields `compare` reads."""
    per_episode = [
        {
            "index": i,
            "seed": seed,
            "success": ok,
            "steps": 210 if ok else 700,
            "stage": "assembled" if ok else "leg_grasped",
            "primitives_visited": [],
            "policy_ms_per_step": 9.0,
            "insertion": {"offset_mm": 1.5 if ok else 6.0},
        }
        for i, (seed, ok) in enumerate(sorted(successes.items()))
    ]
    doc = {
        "per_episode": per_episode,
        "settings": {
            "policy": {"kind": "checkpoint", "path": policy},
            "randomness": randomness,
            "env_kwargs": {"image_size": 96, "randomness": randomness},
        },
    }
    path.write_text(json.dumps(doc))
    return path


def test_exact_mcnemar_p_values() -> None:
    # two-sided binomial test of the discordant pairs: 1 vs 5 -> 2 * (1 + 6) / 64
    assert mcnemar_exact(1, 5) == pytest.approx(14 / 64)
    assert mcnemar_exact(5, 1) == pytest.approx(14 / 64)
    assert mcnemar_exact(3, 3) == pytest.approx(1.0)
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(0, 10) == pytest.approx(2 / 1024)


def test_paired_counts_on_merged_files(tmp_path: Path) -> None:
    a1 = _result(tmp_path / "a1.json", {0: True, 1: True, 2: False})
    a2 = _result(tmp_path / "a2.json", {3: False, 4: True})
    b = _result(tmp_path / "b.json", {0: True, 1: False, 2: True, 3: True, 4: True, 9: True})
    result = compare([load_group([a1, a2], "a"), load_group([b])])
    ref, other = result["policies"]
    assert (ref["name"], ref["episodes"], ref["successes"]) == ("a", 5, 3)
    assert (other["name"], other["episodes"], other["successes"]) == ("b", 6, 5)
    p = other["paired"]
    # seeds 0-4 are shared: both {0, 4}, only a {1}, only b {2, 3}; seed 9 is b's alone
    assert (p["seeds"], p["both"], p["only_reference"], p["only_this"], p["neither"]) == (5, 2, 1, 2, 0)
    assert p["seeds_only_in_one"] == 1
    assert p["difference_points"] == pytest.approx(20.0)
    assert p["mcnemar_p"] == pytest.approx(1.0)
    assert ref["stage_reached"]["assembled"] == 3 and ref["stage_reached"]["leg_grasped"] == 2


def test_cli_prints_the_table_and_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _result(tmp_path / "flat.json", {s: s % 2 == 0 for s in range(10)})
    b = _result(tmp_path / "hier.json", {s: s < 8 for s in range(10)})
    out = tmp_path / "cmp.json"
    assert run(["compare", str(a), str(b), "--names", "flat,hier", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "flat" in text and "5/10 = 50 %" in text and "8/10 = 80 %" in text
    assert "+30.0 points over 10 seeds" in text
    doc = json.loads(out.read_text())
    assert doc["reference"] == "flat" and doc["policies"][1]["paired"]["only_this"] == 4


def test_common_seeds_and_the_insertion_counts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _result(tmp_path / "a.json", {s: s % 2 == 0 for s in range(10)})  # 5 of 10
    b = _result(tmp_path / "b.json", {s: True for s in range(6)})  # seeds 0-5 only
    own = compare([load_group([a]), load_group([b])])
    assert own["policies"][0]["episodes"] == 10 and not own["common_seeds"]
    common = compare([load_group([a]), load_group([b])], common_seeds=True)
    ref, other = common["policies"]
    assert (ref["episodes"], ref["successes"], other["episodes"]) == (6, 3, 6)
    assert other["paired"] == own["policies"][1]["paired"] | {"seeds_only_in_one": 0}
    # every test record came down at the rim: successes 1.5 mm off the axis, failures 6 mm
    assert (ref["insertion"]["came_down"], ref["insertion"]["first_within_catch"]) == (6, 3)
    assert run(["compare", str(a), str(b), "--common-seeds"]) == 0
    text = capsys.readouterr().out
    assert "3/6 = 50 %" in text and "3 / 6; 0 (0)" in text and "6 / 6; 0 (0)" in text
    far = _result(tmp_path / "far.json", {500: True})
    assert run(["compare", str(a), str(b), str(far), "--common-seeds"]) == 2
    assert "share no seed" in capsys.readouterr().err


def test_training_draws_under_one_label_pool(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A label given twice names two training draws: rows flat#1/flat#2, and draw i paired with draw i."""
    f1 = _result(tmp_path / "f1.json", {s: s < 4 for s in range(10)})  # 4 of 10
    h1 = _result(tmp_path / "h1.json", {s: s < 7 for s in range(10)})  # only h1: seeds 4-6
    f2 = _result(tmp_path / "f2.json", {s: s >= 5 for s in range(10)})  # 5 of 10
    # only h2: seeds 0 and 4; only f2: none
    h2 = _result(tmp_path / "h2.json", {s: s >= 4 or s == 0 for s in range(10)})
    out = tmp_path / "pooled.json"
    args = [
        "compare",
        str(f1),
        str(h1),
        str(f2),
        str(h2),
        "--names",
        "flat,hier,flat,hier",
        "--json",
        str(out),
    ]
    assert run(args) == 0
    text = capsys.readouterr().out
    assert "flat#1" in text and "hier#2" in text and "pooled over training draws" in text
    flat, hier = json.loads(out.read_text())["pooled"]
    assert (flat["name"], flat["draws"], flat["successes"], flat["episodes"]) == ("flat", 2, 9, 20)
    assert "paired" not in flat
    p = hier["paired"]
    # draw 1: only hier 3, only flat 0; draw 2: only hier 2, only flat 0 -> 5 of 20 units, +25 points
    assert (p["units"], p["only_this"], p["only_reference"], p["both"]) == (20, 5, 0, 4 + 5)
    assert p["per_draw_points"] == [pytest.approx(30.0), pytest.approx(20.0)]
    assert p["difference_points"] == pytest.approx(25.0)
    assert p["mcnemar_p"] == pytest.approx(mcnemar_exact(0, 5))
    assert "p = 0.062" in text  # 0 vs 5 discordant: 2 / 32
    # a single draw per label pools nothing
    assert compare([load_group([f1], "flat"), load_group([h1], "hier")])["pooled"] == []
    # draws that do not line up are refused
    assert run(["compare", str(f1), str(h1), str(h2), "--names", "flat,hier,hier"]) == 2
    assert "same number of draws" in capsys.readouterr().err


@pytest.mark.parametrize(
    "make_args, needle",
    [
        (lambda d: [str(d / "missing.json"), str(d / "b.json")], "does not exist"),
        (lambda d: [str(d / "garbage.json"), str(d / "b.json")], "is not JSON"),
        (lambda d: [str(d / "config.json"), str(d / "b.json")], "not a rollout result"),
        (lambda d: [str(d / "b.json")], "at least two"),
        (lambda d: [f"{d / 'b.json'},{d / 'b.json'}", str(d / "b.json")], "in both"),
        (lambda d: [str(d / "b.json"), str(d / "med.json")], "randomness"),
        (lambda d: [str(d / "b.json"), str(d / "far.json")], "share no seed"),
        (lambda d: [str(d / "b.json"), str(d / "b.json"), "--names", "one"], "one per policy"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], make_args, needle: str
) -> None:
    _result(tmp_path / "b.json", {0: True, 1: False})
    _result(tmp_path / "med.json", {0: True, 1: False}, randomness="med")
    _result(tmp_path / "far.json", {500: True})
    (tmp_path / "garbage.json").write_text("{not json")
    (tmp_path / "config.json").write_text(json.dumps({"policy": {}}))
    out = tmp_path / "keep.json"
    out.write_text("old")
    assert run(["compare", *make_args(tmp_path), "--json", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and needle in err and "\n" not in err
    assert out.read_text() == "old"  # nothing written over an earlier file on an error


def test_real_expert_rollouts_compare(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Two `rollout --json` files of the same seeds (here the expert twice) compare as identical."""
    files = []
    for name in ("a", "b"):
        path = tmp_path / f"{name}.json"
        args = ["rollout", "--episodes", "2", "--no-cameras", "--no-progress", "--json", str(path)]
        assert run(args) == 0
        files.append(str(path))
    assert run(["compare", *files]) == 0
    text = capsys.readouterr().out
    assert "+0.0 points over 2 seeds" in text and "p = 1.000" in text
