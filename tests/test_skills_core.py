"""Skills building blocks on synthetic data: budget split, modality selection, switching rule,
selector training/save/load, and the hierarchical policy's action-queue flush (fake skill policies)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cmaskill.errors import UserError
from cmaskill.skills.budget import split_budget
from cmaskill.skills.hierarchical import MANIFEST_FILE, HierarchicalPolicy
from cmaskill.skills.selection import SelectionRule, select_modalities
from cmaskill.skills.selector import SelectorConfig, SkillSelector, train_selector
from cmaskill.skills.switching import SkillSwitcher, SwitchRule, apply_switching
from cmaskill_sim import names


# ---- budget -------------------------------------------------------------------------------------
def test_budget_equal_matches_paper() -> None:
    assert split_budget(1_200_000, [5] * 6) == [200_000] * 6


@pytest.mark.parametrize("total", [6, 7, 11, 1001, 999_999])
def test_budget_exact_sum_and_min_one(total: int) -> None:
    frames = [1000, 10, 1, 300, 5000, 2]
    for mode in ("equal", "matched"):
        out = split_budget(total, frames, mode)
        assert sum(out) == total and min(out) >= 1 and len(out) == 6


def test_budget_matched_follows_the_weights() -> None:
    out = split_budget(1000, [100, 300, 600], "matched")
    assert out[0] < out[1] < out[2]
    assert abs(out[2] - 600) <= 2


def test_budget_matched_follows_the_flat_runs_sampling() -> None:
    """Expert labels: a skill's share is its primitive's share of a balanced run's draws, f^(1-B)/sum;
    any labelling: the weights summed over the skill's frames; balance 0 = frame shares."""
    from cmaskill.skills.budget import matched_exposure

    prim = [np.array([0] * 10 + [1] * 90), np.array([0] * 10 + [1] * 90)]  # shares 0.1 / 0.9
    share = matched_exposure(prim, prim, 2, 0.5)
    assert share == pytest.approx([0.1**0.5 / (0.1**0.5 + 0.9**0.5), 0.9**0.5 / (0.1**0.5 + 0.9**0.5)])
    assert matched_exposure(prim, prim, 2, 0.0) == pytest.approx([0.1, 0.9])
    assert matched_exposure(prim, prim, 2, 1.0) == pytest.approx([0.5, 0.5])
    # a skill holding all of primitive 0 and half of primitive 1's frames
    other = [np.array([0] * 10 + [0] * 45 + [1] * 45)] * 2
    half_of_1 = 0.5 * 0.9**0.5 / (0.1**0.5 + 0.9**0.5)
    assert matched_exposure(prim, other, 2, 0.5) == pytest.approx([1 - half_of_1, half_of_1])
    assert split_budget(100, matched_exposure(prim, prim, 2, 1.0), "matched") == [50, 50]
    unknown = [np.full(100, -1)] * 2  # no expert primitives: that run was not balanced
    assert matched_exposure(unknown, prim, 2, 0.5) == pytest.approx([0.1, 0.9])
    with pytest.raises(UserError, match="must match"):
        matched_exposure(prim, [np.zeros(3, int)] * 2, 2, 0.5)


def test_budget_bad_inputs() -> None:
    with pytest.raises(UserError, match="total_steps"):
        split_budget(3, [1] * 6)
    with pytest.raises(UserError, match="mode"):
        split_budget(10, [1, 1], "random")
    with pytest.raises(UserError, match="no"):
        split_budget(10, [1, 0], "matched")
    with pytest.raises(UserError, match="mode"):
        split_budget(10, [1, 1], "loss")


# ---- modality selection -------------------------------------------------------------------------
def _importance() -> tuple[dict, dict]:
    mods = list(names.MODALITIES)
    # skill 0 attends to the front camera and proprio, skill 1 almost only to tactile
    p0 = np.array([0.45, 0.05, 0.45, 0.05])
    p1 = np.array([0.05, 0.10, 0.05, 0.80])
    imp = {"demo_0": np.stack([p0] * 5 + [p1] * 5), "demo_1": np.stack([p0] * 3 + [p1] * 7)}
    lab = {"demo_0": np.array([0] * 5 + [1] * 5), "demo_1": np.array([0] * 3 + [1] * 7)}
    assert imp["demo_0"].shape[1] == len(mods)
    return imp, lab


def test_selection_default_threshold() -> None:
    imp, lab = _importance()
    sel = select_modalities(imp, lab, names.MODALITIES, ["a", "b"])
    assert sel[0].threshold == pytest.approx(1 / 8)
    assert sel[0].modalities == [names.FRONT_RGB, names.PROPRIO]
    assert sel[1].modalities == [names.TACTILE]
    assert sel[1].frames == 12
    assert sum(sel[0].mean_importance.values()) == pytest.approx(1.0)
    json.dumps([s.to_dict() for s in sel])  # JSON-able, saved in each skill's config


def test_selection_threshold_leaving_no_modality_is_user_error() -> None:
    imp, lab = _importance()
    with pytest.raises(UserError, match="no modality"):
        select_modalities(imp, lab, names.MODALITIES, ["a", "b"], SelectionRule(threshold=0.5))
    with pytest.raises(UserError, match="threshold"):
        SelectionRule(threshold=0.0)


def test_selection_length_mismatch_is_user_error() -> None:
    imp, lab = _importance()
    lab["demo_0"] = lab["demo_0"][:-1]
    with pytest.raises(UserError, match="steps"):
        select_modalities(imp, lab, names.MODALITIES, ["a", "b"])


# ---- switching ----------------------------------------------------------------------------------
def test_hysteresis_ignores_short_flicker() -> None:
    rule = SwitchRule(confirm_steps=3, monotone=False)
    preds = [0, 0, 1, 0, 1, 1, 0, 0, 1, 1, 1, 1]
    assert apply_switching(preds, rule) == [0] * 10 + [1, 1]
    # without hysteresis it chatters
    noh = apply_switching(preds, SwitchRule(confirm_steps=1, monotone=False))
    assert sum(a != b for a, b in zip(noh, noh[1:], strict=False)) >= 5


def test_monotone_regress_needs_timeout() -> None:
    rule = SwitchRule(confirm_steps=2, monotone=True, regress_after=5)
    preds = [0, 1, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0]
    out = apply_switching(preds, rule)
    assert out[:3] == [0, 0, 1]
    assert out[6] == 1  # four backward predictions are not enough
    assert out[-1] == 0  # five consecutive ones are
    sw = SkillSwitcher(rule)
    for p in preds:
        sw.update(p)
    assert sw.switches == 2


# ---- selector -----------------------------------------------------------------------------------
def _synthetic_demos(n: int, seed: int) -> list[tuple[dict, np.ndarray]]:
    """3 skills in order; proprio dim 0 carries a noisy per-skill level, tactile jumps in skill 2."""
    rng = np.random.default_rng(seed)
    demos = []
    for _ in range(n):
        lens = rng.integers(15, 30, size=3)
        lab = np.repeat(np.arange(3), lens)
        T = len(lab)
        proprio = rng.normal(0, 0.05, size=(T, names.PROPRIO_DIM)).astype(np.float32)
        proprio[:, 0] += lab.astype(np.float32)
        tactile = np.zeros((T, names.TACTILE_DIM), np.float32)
        tactile[lab == 2] += 5.0
        demos.append(({names.PROPRIO: proprio, names.TACTILE: tactile}, lab))
    return demos


def test_selector_learns_and_round_trips(tmp_path) -> None:
    torch.manual_seed(0)
    cfg = SelectorConfig(epochs=15, hidden=(32,), batch_size=32, progress=True)
    sel = train_selector(_synthetic_demos(8, 0), _synthetic_demos(3, 1), ["a", "b", "c"], cfg)
    assert sel.metrics["valid_accuracy"] > 0.9
    assert sel.metrics["valid_accuracy"] > sel.metrics["chance_accuracy"]
    sel.save(tmp_path / "sel")
    back = SkillSelector.load(tmp_path / "sel")
    arrays, _ = _synthetic_demos(1, 2)[0]
    x = sel.features_of(arrays)
    np.testing.assert_array_equal(sel.predict_proba(x), back.predict_proba(x))
    # online prediction equals the offline window features (same padding, same progress prior)
    back.reset()
    online = [int(np.argmax(back.predict({k: v[t] for k, v in arrays.items()}))) for t in range(20)]
    assert online == sel.predict_trajectory(arrays)[:20].tolist()
    assert back.config.switch == cfg.switch


def test_selector_load_bad_dir(tmp_path) -> None:
    with pytest.raises(UserError, match="not a skill selector"):
        SkillSelector.load(tmp_path)


# ---- hierarchical policy ------------------------------------------------------------------------
class FakeSkillPolicy:
    """Plans chunks of 4 actions filled with its id; counts resets; the queue shows flushing."""

    def __init__(self, skill: int, modalities: list[str]) -> None:
        self.skill, self.modalities, self.resets, self.queue = skill, modalities, 0, []
        self.last_attention = {m: 1.0 / len(modalities) for m in modalities}

    def reset(self) -> None:
        self.resets += 1
        self.queue = []
        self.primed: list = []

    def prime(self, observations: list) -> None:
        self.reset()
        self.primed = list(observations)

    def select_action(self, obs: dict) -> np.ndarray:
        for m in self.modalities:
            assert m in obs
        if not self.queue:
            self.queue = [np.full(names.ACTION_DIM, self.skill, np.float32) for _ in range(4)]
        return self.queue.pop(0)


class ScriptedSelector(SkillSelector):
    """A selector whose prediction follows a script (for testing the hierarchy alone)."""

    def __init__(self, script: list[int], k: int) -> None:
        super().__init__(
            SelectorConfig(switch=SwitchRule(confirm_steps=2)), [f"s{i}" for i in range(k)], 1, 1.0
        )
        self.script = script

    def reset(self) -> None:
        self._i = 0

    def predict(self, obs: dict) -> np.ndarray:
        p = np.zeros(self.n_skills)
        p[self.script[self._i]] = 1
        self._i += 1
        return p


def test_hierarchical_flushes_queue_on_switch() -> None:
    pols = [FakeSkillPolicy(0, [names.PROPRIO]), FakeSkillPolicy(1, [names.TACTILE])]
    h = HierarchicalPolicy(ScriptedSelector([0, 0, 1, 1, 1, 1, 1], 2), pols)
    obs = [{names.PROPRIO: np.full(16, t), names.TACTILE: np.zeros(38)} for t in range(7)]
    acts = [h.select_action(o)[0] for o in obs]
    # skill 0 acts for 3 steps (switch confirmed at step 3), then skill 1 acts at once
    assert acts == [0, 0, 0, 1, 1, 1, 1]
    # skill 0 had 1 queued action left when the switch came; skill 1 was reset on entry and handed
    # the steps skill 0 ran as its observation history
    assert pols[1].resets == 2 and len(pols[1].queue) == 0
    assert [o[names.PROPRIO][0] for o in pols[1].primed] == [0, 1, 2]
    assert [o[names.PROPRIO][0] for o in pols[0].primed] == [0]  # step 0: the first observation
    assert h.primitive == "s1"
    assert h.last_attention == {names.TACTILE: 1.0}
    info = h.episode_stats()
    assert info["skill_sequence"] == ["s0", "s1"] and info["switches"] == 1
    assert info["skill_segments"][1] == {"skill": "s1", "start": 3, "steps": 4}
    h.reset()
    assert h.episode_stats()["switches"] == 0


def test_hierarchical_load_honours_modalities(tmp_path) -> None:
    cfg = SelectorConfig(epochs=1, hidden=(8,))
    sel = train_selector(_synthetic_demos(2, 0), [], ["a", "b", "c"], cfg)
    sel.save(tmp_path / "selector")
    skills = [
        {"index": i, "name": n, "dir": f"skill_{i}_{n}", "modalities": m}
        for i, (n, m) in enumerate(
            zip("abc", [[names.PROPRIO], [names.TACTILE], [names.PROPRIO, names.TACTILE]], strict=True)
        )
    ]
    for s in skills:
        (tmp_path / s["dir"]).mkdir()
        (tmp_path / s["dir"] / "mods.json").write_text(json.dumps(s["modalities"]))
    manifest = {"skills": skills, "selector": "selector", "complete": True}
    (tmp_path / MANIFEST_FILE).write_text(json.dumps(manifest))

    def loader(path, device):
        return FakeSkillPolicy(0, json.loads((path / "mods.json").read_text()))

    h = HierarchicalPolicy.load(tmp_path, policy_loader=loader)
    assert [p.modalities for p in h.policies] == [s["modalities"] for s in skills]
    # a skill policy trained on other modalities than the manifest says is refused
    (tmp_path / "skill_0_a" / "mods.json").write_text(json.dumps([names.FRONT_RGB]))
    with pytest.raises(UserError, match="modalities"):
        HierarchicalPolicy.load(tmp_path, policy_loader=loader)
    manifest["complete"] = False
    (tmp_path / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(UserError, match="unfinished"):
        HierarchicalPolicy.load(tmp_path, policy_loader=loader)


def test_selector_with_image_thumbnails() -> None:
    demos = []
    for arrays, lab in _synthetic_demos(4, 3):
        img = np.zeros((len(lab), 32, 32, 3), np.uint8)
        img[lab == 1] = 200  # the camera alone tells skill 1 apart
        demos.append(({**arrays, names.WRIST_RGB: img}, lab))
    cfg = SelectorConfig(
        features=(names.WRIST_RGB, names.PROPRIO), progress=True, epochs=5, hidden=(16,), batch_size=32
    )
    sel = train_selector(demos, demos[:1], ["a", "b", "c"], cfg)
    # 8x8 grey thumbnail (64) + proprio (16) per step, 2 steps, + progress
    assert sel.model.net[0].in_features == 2 * (64 + names.PROPRIO_DIM) + 1
    sel.reset()
    with pytest.raises(UserError, match="lacks"):
        sel.predict({names.PROPRIO: np.zeros(16, np.float32)})


def test_regress_by_vote_moves_back_through_flicker() -> None:
    """A missed grasp: the selector names the earlier skill most of the time, not every time. No run of
    five agreeing predictions comes, so the consecutive rule stays; five of the last eight move back."""
    preds = [0, 1, 1, 0, 1, 0, 0, 1, 0, 0, 1, 0, 1]
    consecutive = SwitchRule(confirm_steps=2, monotone=True, regress_after=5)
    assert apply_switching(preds, consecutive)[-1] == 1
    vote = SwitchRule(confirm_steps=2, monotone=True, regress_after=5, regress_window=8)
    out = apply_switching(preds, vote)
    # active 1 from step 2; the window (steps 2..) reaches five earlier-skill votes at step 9
    assert out[:9] == [0, 0] + [1] * 7 and out[9] == 0
    assert out[-1] == 0  # and forward again needs the usual run of two agreeing predictions
    # the target is the earlier skill named most often; a tie goes to the later one
    tie = SwitchRule(confirm_steps=1, monotone=True, regress_after=4, regress_window=4, max_jump=None)
    assert apply_switching([3, 1, 2, 1, 2], tie)[-1] == 2
    most = SwitchRule(confirm_steps=1, monotone=True, regress_after=4, regress_window=4, max_jump=None)
    assert apply_switching([3, 1, 2, 1, 1], most)[-1] == 1
    # a window equal to the vote count is the consecutive rule
    same = SwitchRule(confirm_steps=2, monotone=True, regress_after=5, regress_window=5)
    for seq in (preds, [0, 1, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0], [0, 2, 2, 1, 1, 1, 1, 1, 0, 1]):
        assert apply_switching(seq, same) == apply_switching(seq, consecutive)
    with pytest.raises(UserError, match="regress_window"):
        SwitchRule(regress_after=5, regress_window=4)


def test_forward_jump_is_limited() -> None:
    rule = SwitchRule(confirm_steps=2, monotone=True, max_jump=1)
    assert apply_switching([0, 3, 3, 3, 3, 3, 3], rule) == [0, 0, 1, 1, 2, 2, 3]
    free = SwitchRule(confirm_steps=2, monotone=True, max_jump=None)
    assert apply_switching([0, 3, 3, 3], free) == [0, 0, 3, 3]


def test_mixed_forward_predictions_do_not_confirm() -> None:
    rule = SwitchRule(confirm_steps=3, monotone=True, max_jump=1)
    assert apply_switching([0, 2, 5, 3, 1, 4, 2, 5], rule) == [0] * 8


def test_paired_difference_interval_treats_demos_as_units() -> None:
    """Windows of one demo share a demo-level offset. An interval that counted windows as independent
    would cover the true difference far less than 95 % of the time; the cluster-robust one covers it
    about 95 % of the time."""
    from cmaskill.skills.compare import paired_difference

    rng = np.random.default_rng(0)
    demos, per_demo, true_diff = 6, 40, 0.01
    demo = np.repeat(np.arange(demos), per_demo)
    covered = naive_covered = 0
    trials = 400
    for _ in range(trials):
        offset = rng.normal(0, 0.02, demos)[demo]  # correlated within a demo
        base = rng.gamma(2.0, 0.01, demo.shape)
        skill = base + true_diff + offset + rng.normal(0, 0.005, demo.shape)
        ci = paired_difference(skill, base, demo)
        covered += ci["diff_low"] <= true_diff <= ci["diff_high"]
        d = skill - base
        half = 1.96 * d.std(ddof=1) / np.sqrt(len(d))
        naive_covered += d.mean() - half <= true_diff <= d.mean() + half
    assert 0.90 <= covered / trials <= 0.99
    assert naive_covered / trials < 0.6
    one = paired_difference(np.ones(5), np.zeros(5), np.zeros(5, int))  # one demo: no interval
    assert one["diff"] == 1.0 and np.isnan(one["diff_low"]) and one["demos"] == 1
