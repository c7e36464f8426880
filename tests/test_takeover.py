"""`collect --takeover`: a policy drives until its missed insertion, then the scripted expert takes over.

The "policy" here is the scripted expert itself, made to miss on purpose (``recovery=1``: its stud comes
down 4-8 mm off the axis onto the sleeve wall) or not: real simulator, no learned network needed."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from fakes import FAKE_SOURCE

from cmaskill.data import schema
from cmaskill.data.collect import CollectConfig, collect
from cmaskill.data.dataset import WindowDataset
from cmaskill.errors import UserError
from cmaskill.improve import takeover
from cmaskill_sim import names
from cmaskill_sim.expert import ScriptedExpert

INSERT, SCREW = names.PRIMITIVES.index("insert"), names.PRIMITIVES.index("screw")


class _ExpertAsPolicy:
    """The rollout runner's policy interface over a scripted expert (reset(seed), select_action)."""

    def __init__(self, recovery: float) -> None:
        self.recovery = recovery

    def reset(self, seed: int | None = None) -> None:
        self.expert = ScriptedExpert(seed=int(seed or 0), recovery=self.recovery)
        self.started = False

    def select_action(self, obs):
        if not self.started:
            self.expert.reset(obs)
            self.started = True
        return self.expert.act(obs)


def _collect(tmp_path: Path, monkeypatch, recovery: float, **kw):
    monkeypatch.setattr(takeover, "_policy", lambda settings: _ExpertAsPolicy(recovery))
    run = tmp_path / "run"
    run.mkdir(exist_ok=True)
    out = tmp_path / f"takeover_{recovery}.h5"
    cfg = CollectConfig(n=1, out=str(out), seed=4, cameras=(), workers=1, max_attempts=1)
    source = takeover.takeover_source(takeover.TakeoverSettings(policy=str(run), **kw))
    assert source.name == "takeover" and cfg.resolved_max_attempts(source) == 1
    return out, collect(cfg, progress=False, source=source)


def test_takeover_after_a_miss_records_the_expert_recovery(tmp_path: Path, monkeypatch) -> None:
    out, summary = _collect(tmp_path, monkeypatch, recovery=1.0, keep_before=4, press_steps=3)
    assert summary["successful_demos"] == 1
    with h5py.File(out, "r") as f:
        grp = f["data/demo_0"]
        marked = grp[schema.DELIBERATE][()]
        labels = grp[schema.PRIMITIVE][()]
        n = grp[schema.ACTIONS].shape[0]
        info = json.loads(grp.attrs["info"])
    t = info["takeover"]
    assert t["first_insertion"]["offset_mm"] >= 2.0  # the miss the expert was made to make
    assert t["takeover_step"] - t["start_step"] == 4 and t["episode_steps"] - t["start_step"] == n
    # the kept policy steps: insert, marked; the expert's steps: not marked, insert then screw
    assert marked[:4].all() and not marked[4:].any()
    assert (labels[:4] == INSERT).all() and labels[4] == INSERT and labels[-1] == SCREW
    assert np.all(np.diff(labels) >= 0)
    assert info["expert"]["insert_attempts"] == 1 and info["expert"]["insert_misses"] == 0
    # --deliberate skip trains on none of the windows whose executed actions include a policy step
    keep = WindowDataset(out, [names.PROPRIO], mask=None)
    skip = WindowDataset(out, [names.PROPRIO], mask=None, skip_deliberate=8)
    assert len(keep) - len(skip) == 4
    from cmaskill.data.info import describe

    desc = describe(out)
    assert desc["takeover_demos"] == 1 and desc["early_takeover_demos"] == 0


def test_early_takeover_re_aligns_before_contact(tmp_path: Path, monkeypatch) -> None:
    # --takeover-above 15: the expert takes over during the off-axis descent, before the stud touches
    out, summary = _collect(tmp_path, monkeypatch, recovery=1.0, above_rim_mm=15.0)
    assert summary["successful_demos"] == 1
    with h5py.File(out, "r") as f:
        grp = f["data/demo_0"]
        actions, marked = grp[schema.ACTIONS][()], grp[schema.DELIBERATE][()]
        labels = grp[schema.PRIMITIVE][()]
        info = json.loads(grp.attrs["info"])
    t = info["takeover"]
    assert t["first_insertion"] is None  # the policy never came down to the rim
    assert 3.0 <= t["trigger"]["above_rim_mm"] < 15.0 and t["trigger"]["offset_mm"] >= 2.0
    assert t["takeover_step"] - t["start_step"] == 4 and marked[:4].all() and not marked[4:].any()
    assert labels[4] == INSERT and labels[-1] == SCREW and info["expert"]["insert_attempts"] == 1
    # no lift back: the expert's first targets stay at or below the policy's last commanded height
    assert actions[4:8, 2].max() <= actions[3, 2] + 1e-3
    from cmaskill.data.info import describe

    assert describe(out)["early_takeover_demos"] == 1
    # the aligned policy is not taken over: its descent stays within 2 mm of the axis
    _, summary = _collect(tmp_path, monkeypatch, recovery=0.0, above_rim_mm=15.0)
    assert summary["successful_demos"] == 0 and summary["failures"] == 1


def test_takeover_skips_an_insertion_that_was_not_a_miss(tmp_path: Path, monkeypatch) -> None:
    out, summary = _collect(tmp_path, monkeypatch, recovery=0.0)
    assert summary["successful_demos"] == 0 and summary["failures"] == 1
    assert summary["failure_reasons"] == {"first insertion under 2.0 mm off the axis: not a miss": 1}


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"policy": "no/such/run"}, "no such run"),
        ({"policy": ".", "min_offset_mm": -1.0}, "min_offset_mm"),
        ({"policy": ".", "press_steps": -2}, "press_steps"),
        ({"policy": ".", "colour": 3}, "bad takeover settings"),
        ({"policy": ".", "above_rim_mm": 2.0}, "above_rim_mm"),
        ({"policy": ".", "above_rim_mm": "high"}, "above_rim_mm"),
    ],
)
def test_bad_takeover_settings_are_one_line(kw, match) -> None:
    with pytest.raises(UserError, match=match):
        takeover.TakeoverSettings.from_dict(kw)


def test_takeover_refuses_the_expert_mistake_options(tmp_path: Path) -> None:
    source = takeover.takeover_source(takeover.TakeoverSettings(policy="."))
    with pytest.raises(UserError, match="drop --recovery"):
        collect(CollectConfig(n=1, out=str(tmp_path / "x.h5"), recovery=0.5), source=source)
    assert not (tmp_path / "x.h5").exists()


def test_merge_keeps_the_first_files_validation_demos(tmp_path: Path, capsys) -> None:
    from cli.main import run
    from cmaskill.data.dataset import mask_demos
    from cmaskill.data.info import describe

    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    for path, n, seed in ((a, 10, 0), (b, 3, 100)):
        collect(CollectConfig(n=n, out=str(path), seed=seed, workers=1), progress=False, source=FAKE_SOURCE)
    out = tmp_path / "ab.h5"
    assert run(["merge", str(a), str(b), "--out", str(out)]) == 0
    assert "13 demos (3 added to mask/train" in capsys.readouterr().out
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb, h5py.File(out, "r") as fo:
        assert mask_demos(fo, "valid") == mask_demos(fa, "valid")
        assert set(mask_demos(fo, "train")) == set(mask_demos(fa, "train")) | {
            "demo_10",
            "demo_11",
            "demo_12",
        }
        np.testing.assert_array_equal(fo["data/demo_11/actions"][()], fb["data/demo_1/actions"][()])
        for key in ("total", "attempts"):
            assert fo["data"].attrs[key] == fa["data"].attrs[key] + fb["data"].attrs[key]
    assert describe(out)["demos"] == 13
    # the merged file is not one collect run's: --resume refuses it, and nothing is overwritten
    with pytest.raises(UserError, match="other settings"):
        collect(CollectConfig(n=20, out=str(out), workers=1, resume=True), progress=False, source=FAKE_SOURCE)
    assert run(["merge", str(a), str(b), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert run(["merge", str(a), "--out", str(tmp_path / "c.h5")]) == 2
    assert run(["merge", str(a), str(tmp_path / "missing.h5"), "--out", str(tmp_path / "c.h5")]) == 2
    assert not (tmp_path / "c.h5").exists()


def test_cli_takeover_bad_run_is_one_line_and_exit_2(tmp_path: Path, capsys) -> None:
    from cli.main import run

    out = tmp_path / "t.h5"
    assert run(["collect", "--n", "1", "--takeover", str(tmp_path / "nope"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "no such run" in err and len(err.splitlines()) == 1 and "Traceback" not in err
    (tmp_path / "empty").mkdir()
    assert run(["collect", "--n", "1", "--takeover", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert "not a policy checkpoint" in capsys.readouterr().err
    assert run(["collect", "--n", "1", "--takeover-above", "15", "--out", str(out)]) == 2
    assert "needs --takeover" in capsys.readouterr().err
    assert not out.exists()


def test_takeover_policy_kind_follows_the_run(tmp_path: Path) -> None:
    flat, skills = tmp_path / "flat", tmp_path / "skills"
    flat.mkdir()
    skills.mkdir()
    (skills / "skills.json").write_text("{}")
    assert takeover.TakeoverSettings(policy=str(flat)).spec().kind == "checkpoint"
    assert takeover.TakeoverSettings(policy=str(skills)).spec().kind == "hierarchical"
