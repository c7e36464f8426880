"""A tiny end-to-end skills run: train-skills (6 tiny policies + selector) on a fake demo file, the
comparison with a tiny whole-trajectory policy, loading the hierarchy with its per-skill modality
subsets, and a short hierarchical rollout through the evaluation runner (fake env, no simulator)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_skills_plan import _attention_file, make_demo_file

from cmaskill.rollout import PolicySpec, evaluate, format_summary, primitives_in_order
from cmaskill.skills.hierarchical import HierarchicalPolicy
from cmaskill.skills.selector import SelectorConfig
from cmaskill.skills.train_skills import TrainSkillsConfig, train_skills
from cmaskill.train import TrainConfig, train
from cmaskill_sim import names

TINY = {
    "policy": {
        "down_dims": [16, 32],
        "token_dim": 16,
        "cma_heads": 2,
        "horizon": 8,
        "n_action_steps": 4,
        "num_inference_steps": 2,
    },
    "val_items": 16,
    "mse_items": 2,
    "log_every": 1,
    "warmup_steps": 1,
}


class FakeOneLegEnv:
    """Low-dim observations only; proprio dim 0 ramps through the six primitives' levels."""

    def __init__(self, randomness: str = "low", cameras: tuple[str, ...] = (), **_: object) -> None:
        self.cameras = tuple(cameras)

    def _obs(self) -> dict[str, np.ndarray]:
        p = np.zeros(names.PROPRIO_DIM, np.float32)
        p[0] = min(5.0, self.t / 3.0)
        tac = np.full(names.TACTILE_DIM, float(p[0] >= 3), np.float32)
        return {names.PROPRIO: p, names.TACTILE: tac}

    def reset(self, seed: int | None = None):
        self.t = 0
        return self._obs(), {"success": False, "stage": names.STAGES[0]}

    def step(self, action):
        assert np.asarray(action).shape == (names.ACTION_DIM,)
        self.t += 1
        return self._obs(), 0.0, False, self.t >= 20, {"success": False, "stage": names.STAGES[0]}

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def skills_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("skills")
    data = make_demo_file(root / "demos.h5", n=20)  # two validation demos, so the comparison has an interval
    base = train(
        TrainConfig(
            data=data, modalities="proprio,tactile", steps=12, out=str(root / "flat"), device="cpu", **TINY
        ),
        progress=False,
    )
    att = _attention_file(root / "att.h5", data)
    cfg = tiny_skills_config(root, data, "skills", modalities="attention", attention=att, selector_epochs=20)
    manifest = train_skills(cfg, progress=False)
    return root, data, manifest, base


def tiny_skills_config(root, data, out: str, selector_epochs: int, **kw) -> TrainSkillsConfig:
    """Tiny skill policies on ``data``, compared with the module's tiny flat run ``root/flat``."""
    return TrainSkillsConfig(
        data=data,
        baseline=str(root / "flat"),
        out=str(root / out),
        device="cpu",
        train_options=TINY,
        selector=SelectorConfig(epochs=selector_epochs, hidden=(32,), batch_size=32),
        compare_windows=16,
        **kw,
    )


def test_train_skills_outputs(skills_run) -> None:
    root, _, manifest, _ = skills_run
    out = root / "skills"
    assert manifest["complete"] and manifest["total_steps"] == 12  # the baseline's budget
    assert [s["steps"] for s in manifest["skills"]] == [2] * 6
    for s in manifest["skills"]:
        assert (out / s["dir"] / "done.json").is_file()
        cfg = json.loads((out / s["dir"] / "config.json").read_text())
        assert cfg["policy"]["modalities"] == s["modalities"]  # the selection is what was trained
        assert cfg["train"]["label_subset"] == [s["index"]]
        assert s["selection"]["threshold"] == pytest.approx(0.25)
        saved = json.loads((out / s["dir"] / "skill.json").read_text())
        assert saved["modalities"] == s["modalities"] and saved["selection"] == s["selection"]
    assert manifest["skills"][0]["modalities"] == [names.PROPRIO]
    assert manifest["skills"][5]["modalities"] == [names.PROPRIO, names.TACTILE]
    m = manifest["selector_metrics"]
    assert m["valid_accuracy"] > m["chance_accuracy"]
    rows = manifest["comparison"]["primitives"]
    assert [r["name"] for r in rows] == list(names.PRIMITIVES)
    assert all(np.isfinite(r["baseline_loss"]) and np.isfinite(r["skills_loss"]) for r in rows)
    for f in ("comparison.csv", "comparison.md", "comparison.png", "skills.json", "selector/selector.json"):
        assert (out / f).is_file(), f


def test_comparison_uses_identical_noise(skills_run) -> None:
    """Scoring the baseline against itself gives ratio exactly 1: same windows, same noise."""
    from cmaskill.policy import DiffusionPolicy
    from cmaskill.skills.compare import score_policies
    from cmaskill.skills.labels import expert_labels, open_demo_file

    root, data, _, _ = skills_run
    flat = DiffusionPolicy.load(root / "flat")
    with open_demo_file(data) as f:
        lab = expert_labels(f)
    res = score_policies(data, lab, flat, [flat] * 6, per_group=8, draws=3)
    assert all(r["ratio"] == 1.0 for r in res["primitives"])
    assert all(r["ratio_low"] == 1.0 == r["ratio_high"] for r in res["primitives"])  # no difference at all
    assert res["draws"] == 3


def test_comparison_draws_are_deterministic_and_average(skills_run) -> None:
    """The same seed gives the same figures; one draw reproduces the batch-mean loss of compute_loss;
    more draws average more noise (a different, nearby estimate)."""
    import torch

    from cmaskill.policy import DiffusionPolicy
    from cmaskill.skills.compare import score_policies
    from cmaskill.skills.labels import expert_labels, open_demo_file

    root, data, manifest, _ = skills_run
    flat = DiffusionPolicy.load(root / "flat")
    skills = [DiffusionPolicy.load(root / "skills" / s["dir"]) for s in manifest["skills"]]
    with open_demo_file(data) as f:
        lab = expert_labels(f)
    one = score_policies(data, lab, flat, skills, per_group=8, draws=1)
    again = score_policies(data, lab, flat, skills, per_group=8, draws=1)
    four = score_policies(data, lab, flat, skills, per_group=8, draws=4)
    assert one == again
    assert [r["baseline_loss"] for r in four["primitives"]] != [r["baseline_loss"] for r in one["primitives"]]
    for r in four["primitives"]:
        assert r["ratio_low"] <= r["ratio"] <= r["ratio_high"] and r["demos"] >= 2
    # per-window losses average to the scalar loss on the same noise
    batch = next(iter(torch.utils.data.DataLoader(_valid_windows(data, flat), batch_size=8)))
    mean, _ = flat.compute_loss(batch, net=flat.ema_net, generator=torch.Generator().manual_seed(5))
    per, _ = flat.compute_loss(
        batch, net=flat.ema_net, generator=torch.Generator().manual_seed(5), reduction="none"
    )
    assert per.shape == (len(batch["action"]),)
    assert float(per.mean()) == pytest.approx(float(mean), rel=1e-6)
    with pytest.raises(ValueError, match="reduction"):
        flat.compute_loss(batch, reduction="sum")


def test_comparison_leaves_out_deliberate_windows_when_a_side_skipped_them(skills_run, tmp_path) -> None:
    """A side trained with --deliberate skip: the windows whose executed actions include a marked step
    are not scored (for both sides), the others are; with every side at keep nothing is left out."""
    import shutil

    import h5py

    from cmaskill.policy import DiffusionPolicy
    from cmaskill.skills.compare import deliberate_skip_steps, score_policies, write_tables
    from cmaskill.skills.labels import expert_labels, mask, open_demo_file

    root, data, manifest, _ = skills_run
    flat = DiffusionPolicy.load(root / "flat")
    skills = [DiffusionPolicy.load(root / "skills" / s["dir"]) for s in manifest["skills"]]
    for policy in (flat, *skills):  # as trained with --deliberate keep
        policy.metadata.setdefault("train_config", {})["deliberate"] = "keep"
    assert deliberate_skip_steps(flat, *skills) == 0
    k = flat.config.n_action_steps
    marked = str(tmp_path / "marked.h5")
    shutil.copy(data, marked)
    with h5py.File(marked, "a") as f:  # as collect --recovery marks a miss: the first 2 insert steps
        demo = sorted(mask(f, "valid"))[0]
        prim = f["data"][demo]["primitive"][:]
        d = np.zeros(len(prim), np.uint8)
        d[np.flatnonzero(prim == 4)[:2]] = 1
        f["data"][demo].create_dataset("deliberate", data=d)
    # the windows of that demo whose first k actions include a marked step, per primitive
    hit = np.array([d[t : t + k].any() for t in range(len(d))])
    lost = {p: int((hit & (prim == p)).sum()) for p in range(len(names.PRIMITIVES))}
    assert lost[3] > 0 and lost[4] == 2

    with open_demo_file(marked) as f:
        lab = expert_labels(f)
    full = score_policies(marked, lab, flat, skills, per_group=10_000)
    flat.metadata.setdefault("train_config", {})["deliberate"] = "skip"
    assert deliberate_skip_steps(flat, *skills) == k
    cut = score_policies(marked, lab, flat, skills, per_group=10_000, skip_deliberate=k)
    assert full["skip_deliberate"] == 0 and cut["skip_deliberate"] == k
    for a, b in zip(full["primitives"], cut["primitives"], strict=True):
        p = list(names.PRIMITIVES).index(a["name"])
        assert a["windows"] - b["windows"] == lost[p]
    write_tables(cut, tmp_path, expert=True)
    assert "are left out" in (tmp_path / "comparison.md").read_text()
    write_tables(full, tmp_path, expert=True)
    assert "are left out" not in (tmp_path / "comparison.md").read_text()


def _valid_windows(data, policy):
    from cmaskill.data.dataset import WindowDataset

    c = policy.config
    return WindowDataset(
        path=data, modalities=list(c.modalities), mask="valid", obs_steps=c.obs_steps, horizon=c.horizon
    )


def test_hierarchy_loads_and_honours_subsets(skills_run) -> None:
    root, _, manifest, _ = skills_run
    h = HierarchicalPolicy.load(root / "skills")
    assert [list(p.config.modalities) for p in h.policies] == [s["modalities"] for s in manifest["skills"]]
    env = FakeOneLegEnv()
    obs, _ = env.reset(seed=0)
    h.reset()
    only = {names.PROPRIO: obs[names.PROPRIO], names.TACTILE: obs[names.TACTILE]}
    a = h.select_action(only)
    assert a.shape == (names.ACTION_DIM,) and np.all(np.isfinite(a))
    assert h.primitive in names.PRIMITIVES


def test_tiny_hierarchical_rollout(skills_run) -> None:
    root, _, manifest, _ = skills_run
    res = evaluate(
        PolicySpec(kind="hierarchical", path=str(root / "skills")),
        episodes=2,
        seed=100,
        progress=False,
        env_factory="test_skills_e2e:FakeOneLegEnv",
    )
    assert res["episodes"] == 2
    assert res["settings"]["env_kwargs"]["cameras"] == []  # no skill and not the selector needs images
    for ep in res["per_episode"]:
        stats = ep["policy_stats"]
        assert ep["steps"] == 20
        assert stats["switches"] == len(stats["skill_sequence"]) - 1
        order = [[s["name"] for s in manifest["skills"]].index(n) for n in stats["skill_sequence"]]
        assert stats["moves_back"] == sum(b < a for a, b in zip(order, order[1:], strict=False))
        assert sum(s["steps"] for s in stats["skill_segments"]) == 20
        assert ep["primitives_visited"] == stats["skill_sequence"]
        # "in order" is judged against the policy's own skills (unsupervised ones have other names)
        assert ep["primitives_in_order"] == (
            ep["primitives_visited"] == [s["name"] for s in manifest["skills"]]
        )
    res["switch"] = {**manifest["switch"], "regress_window": 12, "regress_after": 7}
    line = next(x for x in format_summary(res).splitlines() if x.startswith("switching"))
    assert "7 of the last 12" in line and "switches per episode" in line
    assert primitives_in_order(["skill0", "skill1"], ["skill0", "skill1"])
    assert not primitives_in_order(["skill0", "skill1"])


def test_sampler_settings_reach_every_skill_policy(skills_run) -> None:
    from cmaskill.episodes import make_policy
    from cmaskill.errors import UserError
    from cmaskill.rollout import policy_spec_from_arg

    root, _, _, _ = skills_run
    spec = policy_spec_from_arg(str(root / "skills"), hierarchical=True, sampler={"n_action_steps": 2})
    h = make_policy(spec)
    assert [p.config.n_action_steps for p in h.policies] == [2] * len(h.policies)
    with pytest.raises(UserError, match="exceeds horizon"):  # checked against each skill's config, up front
        policy_spec_from_arg(str(root / "skills"), hierarchical=True, sampler={"n_action_steps": 8})


def test_switch_rule_override_reaches_the_switcher(skills_run) -> None:
    from cmaskill.episodes import make_policy
    from cmaskill.errors import UserError
    from cmaskill.rollout import policy_spec_from_arg

    root, _, manifest, _ = skills_run
    run = str(root / "skills")
    spec = policy_spec_from_arg(run, hierarchical=True, switch={"regress_window": 12, "regress_after": 7})
    rule = make_policy(spec).switcher.rule
    assert (rule.regress_window, rule.regress_after) == (12, 7)
    assert rule.confirm_steps == manifest["switch"]["confirm_steps"]  # the other fields: the run's own
    assert make_policy(policy_spec_from_arg(run, hierarchical=True)).switcher.rule.regress_window is None
    res = evaluate(spec, episodes=1, seed=100, progress=False, env_factory="test_skills_e2e:FakeOneLegEnv")
    assert res["per_episode"][0]["steps"] == 20
    for bad, match in (
        ({"regress_windw": 3}, "unknown switching-rule field"),
        ({"regress_window": 3, "regress_after": 7}, "regress_window"),
    ):
        with pytest.raises(UserError, match=match):
            policy_spec_from_arg(run, hierarchical=True, switch=bad)
    with pytest.raises(UserError, match="--hierarchical"):
        policy_spec_from_arg(run, switch={"regress_window": 12})


def test_skills_started_from_the_flat_run(skills_run) -> None:
    root, data, _, _ = skills_run
    cfg = tiny_skills_config(
        root,
        data,
        "skills_ft",
        modalities="proprio,tactile",
        init_from=str(root / "flat"),
        total_steps=6,
        selector_epochs=2,
    )
    manifest = train_skills(cfg, progress=False)
    assert manifest["init_steps"] == 12 and manifest["total_steps"] == 6
    assert [s["steps"] for s in manifest["skills"]] == [1] * 6
    for s in manifest["skills"]:
        meta = json.loads((root / "skills_ft" / s["dir"] / "policy" / "config.json").read_text())["metadata"]
        assert meta["init_steps_trained"] == 12 and meta["train_config"]["init_from"] == str(root / "flat")
    assert (root / "skills_ft" / "comparison.png").is_file()
