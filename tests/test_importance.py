"""``cmaskill importance``: exact Shapley values (efficiency, symmetry, null players), the document's
shape on a tiny modality-dropout policy, its agreement with the losses it is made of, and bad input."""

from __future__ import annotations

import itertools
import json
import random
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_train_fakes import tiny_run, write_demo_file
from torch.utils.data import Subset

from cli.main import run
from cmaskill.attention import untrained_copy
from cmaskill.data.dataset import WindowDataset
from cmaskill.errors import UserError
from cmaskill.importance import (
    ALL,
    ImportanceConfig,
    coalitions,
    importance_table,
    measure_importance,
    measures_from_losses,
    read_importance,
    shapley_values,
)
from cmaskill.policy import DiffusionPolicy
from cmaskill.segment.io import dataset_fingerprint, save_labels
from cmaskill.skills.compare import spaced_batches, window_losses
from cmaskill_sim import names

PLAYERS = ["a", "b", "c", "d"]


def test_shapley_values_are_efficient_on_a_random_game() -> None:
    rng = random.Random(0)
    table = {frozenset(c): rng.uniform(-1, 3) for c in coalitions(PLAYERS)}
    phi = shapley_values(table.__getitem__, PLAYERS)
    assert sum(phi.values()) == pytest.approx(table[frozenset(PLAYERS)] - table[frozenset()], abs=1e-12)


def test_symmetric_players_get_equal_values_and_null_players_none() -> None:
    """a and b are interchangeable (v counts how many of them are in), d adds nothing, c adds 1."""

    def v(s: frozenset[str]) -> float:
        pair = len(s & {"a", "b"})
        return 2.0 * pair + 3.0 * (pair == 2) + ("c" in s) + 0.5 * pair * ("c" in s)

    phi = shapley_values(v, PLAYERS)
    assert phi["a"] == pytest.approx(phi["b"], abs=1e-12)
    assert phi["d"] == pytest.approx(0.0, abs=1e-12)
    assert sum(phi.values()) == pytest.approx(v(frozenset(PLAYERS)), abs=1e-12)
    # an additive game: each player's value is its own contribution
    weights = {"a": 0.3, "b": -0.2, "c": 1.5, "d": 0.0}
    additive = shapley_values(lambda s: sum(weights[p] for p in s), PLAYERS)
    assert additive == pytest.approx(weights, abs=1e-12)


def test_coalitions_are_every_subset_once() -> None:
    all_ = coalitions(PLAYERS)
    assert (
        len(all_) == 16
        and len({frozenset(c) for c in all_}) == 16
        and all_[0] == ()
        and all_[-1] == tuple(PLAYERS)
    )


def test_an_entry_from_losses_is_efficient() -> None:
    mods = list(names.MODALITIES)
    rng = np.random.default_rng(1)
    losses = {"+".join(c) if c else "none": float(rng.uniform(0.1, 1.0)) for c in coalitions(mods)}
    entry = measures_from_losses(losses, dict.fromkeys(mods, 0.25), mods)
    assert sum(entry["shapley"].values()) == pytest.approx(entry["loss_none"] - entry["loss_all"], abs=1e-12)
    assert entry["masked_loss"]["tactile"] == losses["front_rgb+wrist_rgb+proprio"]
    assert set(entry) == {"shapley", "masked_loss", "attention", "loss_all", "loss_none"}


# ---- a tiny policy trained with modality dropout ---------------------------------------------------

MODS = (names.WRIST_RGB, names.PROPRIO, names.TACTILE)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("importance")
    tiny_run(root, MODS, 0.25)
    tiny_run(root, MODS, 0.0)
    return root


def config(root: Path, **kw: object) -> ImportanceConfig:
    values: dict = dict(
        policy=str(root / "run_0.25"), data=str(root / "demo.h5"), json_path=str(root / "imp.json"), windows=4
    )
    values.update(kw)
    return ImportanceConfig(**values)


@pytest.fixture(scope="module")
def doc(root: Path) -> dict:
    policy = DiffusionPolicy.load(root / "run_0.25")
    return measure_importance(policy, config(root), untrained_copy(policy, 0))


def test_the_document_has_the_agreed_shape(doc: dict) -> None:
    entry_keys = {"shapley", "masked_loss", "attention", "loss_all", "loss_none"}
    assert {"skills", "control", "kendall_tau"} <= set(doc)
    assert list(doc["skills"]) == [*names.PRIMITIVES, ALL] == list(doc["control"]) == list(doc["kendall_tau"])
    for part in ("skills", "control"):
        for entry in doc[part].values():
            assert set(entry) == entry_keys
            for measure in ("shapley", "masked_loss", "attention"):
                assert list(entry[measure]) == list(MODS)
    pairs = {"shapley~masked_loss", "shapley~attention", "masked_loss~attention"}
    pairs |= {"shapley~control_shapley", "attention~control_attention"}
    for taus in doc["kendall_tau"].values():
        assert set(taus) == pairs
        assert all(t is None or -1 <= t <= 1 for t in taus.values())
    # one validation demo: no interval of the masked loss increase (the demos are the units)
    assert doc["masked_increase_ci95"][names.PRIMITIVES[0]] == {m: [None, None] for m in MODS}
    json.dumps(doc, allow_nan=False)  # strict JSON


def test_the_values_agree_with_the_losses_they_come_from(root: Path, doc: dict) -> None:
    """Efficiency on measured losses; attention shares sum to 1; loss_all is the plain (unmasked) loss
    of the same windows and noise; and "all" is the frame-weighted mean of the skills."""
    for part in ("skills", "control"):
        for name, e in doc[part].items():
            assert sum(e["shapley"].values()) == pytest.approx(e["loss_none"] - e["loss_all"], abs=1e-9), name
            assert sum(e["attention"].values()) == pytest.approx(1.0, abs=1e-5)
    frames = doc["settings"]["validation_frames"]
    w = np.array([frames[s] for s in names.PRIMITIVES], float)
    for key in ("loss_all", "loss_none"):
        mean = float(w @ [doc["skills"][s][key] for s in names.PRIMITIVES] / w.sum())
        assert doc["skills"][ALL][key] == pytest.approx(mean, rel=1e-12)
    # the first skill's windows, scored unmasked with the seed importance starts from
    policy = DiffusionPolicy.load(root / "run_0.25")
    ds = WindowDataset(root / "demo.h5", list(MODS), mask="valid", obs_steps=2, horizon=16)
    idx = np.flatnonzero(ds.window_labels() == 0).tolist()
    batches = spaced_batches(Subset(ds, idx), 4)
    plain = window_losses(policy, batches, 0, 2).mean()  # skill 0's noise starts at the seed
    assert doc["skills"][names.PRIMITIVES[0]]["loss_all"] == pytest.approx(float(plain), rel=1e-6)
    assert doc["windows"][names.PRIMITIVES[0]] == 4


def test_the_same_seed_gives_the_same_numbers(root: Path, doc: dict) -> None:
    policy = DiffusionPolicy.load(root / "run_0.25")
    again = measure_importance(policy, config(root), untrained_copy(policy, 0))
    assert again["skills"] == doc["skills"] and again["control"] == doc["control"]


def test_the_table_lists_every_skill_and_modality(doc: dict) -> None:
    table = importance_table(doc)
    for name in (*names.PRIMITIVES, ALL, *MODS):
        assert name in table
    assert "Untrained control" in table and "τ(Shapley, attention)" in table


def test_the_cli_writes_json_table_and_figure(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "imp.json"
    args = ["importance", "--policy", str(root / "run_0.25"), "--data", str(root / "demo.h5")]
    assert run([*args, "--json", str(out), "--windows", "3", "--draws", "1", "--no-untrained-control"]) == 0
    doc = read_importance(out)
    assert doc["control"] == {} and (tmp_path / "importance.png").is_file()
    assert (tmp_path / "importance.md").read_text().startswith("Per skill and modality")
    assert "Shapley order" in capsys.readouterr().out


def test_a_policy_trained_without_dropout_is_refused(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["importance", "--policy", str(root / "run_0.0"), "--data", str(root / "demo.h5")]
    assert run([*args, "--json", str(root / "x.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "--modality-dropout" in err and "\n" not in err
    assert not (root / "x.json").exists()


def test_labels_of_other_data_are_refused(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    other = write_demo_file(tmp_path / "other.h5", n_demos=3, steps=20, modalities=MODS)
    with h5py.File(other, "r") as f:
        lengths = {d: f["data"][d]["actions"].shape[0] for d in f["data"]}
    labels = {d: np.zeros(n, np.int64) for d, n in lengths.items()}
    seg = tmp_path / "seg.h5"
    save_labels(
        seg,
        labels,
        source=str(other),
        source_fingerprint=dataset_fingerprint(other),
        method="x",
        k=1,
        features="t",
    )
    args = ["importance", "--policy", str(root / "run_0.25"), "--data", str(root / "demo.h5")]
    assert run([*args, "--labels", str(seg), "--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "do not match" in err and "\n" not in err


def test_bad_settings_are_refused(root: Path) -> None:
    for bad in ({"windows": 0}, {"draws": -1}, {"seed": -3}):
        with pytest.raises(UserError):
            config(root, **bad)
    with pytest.raises(UserError, match="not an importance file"):
        bad = root / "bad.json"
        bad.write_text("{}")
        read_importance(bad)


def test_the_measures_are_ranked_per_pair_of_measures() -> None:
    """kendall_tau holds tau-b of the measures' orders (checked here on made-up entries)."""
    from cmaskill.importance import rank_agreement

    e = {
        "shapley": {"a": 3.0, "b": 2.0, "c": 1.0},
        "masked_loss": {"a": 3.0, "b": 2.0, "c": 1.0},
        "attention": {"a": 1.0, "b": 2.0, "c": 3.0},
    }
    tau = rank_agreement(e, None)
    assert tau == {"shapley~masked_loss": 1.0, "shapley~attention": -1.0, "masked_loss~attention": -1.0}
    flat = {**e, "attention": {"a": 1.0, "b": 1.0, "c": 1.0}}
    assert rank_agreement(flat, None)["shapley~attention"] is None
    assert list(itertools.islice(coalitions(["x", "y"]), 4)) == [(), ("x",), ("y",), ("x", "y")]


# ---- selection from it (train-skills --modalities importance) --------------------------------------


def synthetic_doc(masked: dict[str, float], joint: dict[str, float], loss_all: float = 1.0) -> dict:
    """One skill "s" over three modalities: masked losses and the losses of some kept coalitions."""
    mods = ["wrist_rgb", "proprio", "tactile"]
    entry = {
        "shapley": dict.fromkeys(mods, 0.0),
        "masked_loss": masked,
        "attention": dict.fromkeys(mods, 1 / 3),
        "loss_all": loss_all,
        "loss_none": 2.0,
    }
    return {
        "skills": {"s": entry},
        "windows": {"s": 10},
        "coalition_loss": {"policy": {"s": joint}},
        "settings": {"modalities": mods},
    }


def test_the_importance_rule_drops_cheap_modalities_while_their_joint_cost_stays_small() -> None:
    from cmaskill.skills.selection import select_from_importance

    masked = {"wrist_rgb": 1.005, "proprio": 1.5, "tactile": 1.01}
    # wrist and tactile each cost < 2 %, but together 5 %: only the cheaper one goes
    doc = synthetic_doc(masked, {"proprio+tactile": 1.005, "proprio": 1.05})
    (sel,) = select_from_importance(doc, ["s"], 0.02)
    assert sel.modalities == ["proprio", "tactile"] and sel.measure == "importance"
    assert sel.mean_importance["proprio"] == pytest.approx(0.5) and sel.dropped_cost == pytest.approx(0.005)
    # together 1.5 %: both go; proprio costs 50 % and stays
    doc = synthetic_doc(masked, {"proprio+tactile": 1.005, "proprio": 1.015})
    assert select_from_importance(doc, ["s"], 0.02)[0].modalities == ["proprio"]
    # a larger tolerance never drops the last modality
    assert select_from_importance(doc, ["s"], 0.9)[0].modalities == ["proprio"]
    # nothing below the tolerance: all kept, no cost recorded
    (kept,) = select_from_importance(doc, ["s"], 0.001)
    assert kept.modalities == ["wrist_rgb", "proprio", "tactile"] and kept.dropped_cost is None


def test_the_importance_rule_refuses_skills_it_has_no_entry_for_and_bad_tolerances() -> None:
    from cmaskill.skills.selection import select_from_importance

    doc = synthetic_doc({"wrist_rgb": 1.0, "proprio": 1.0, "tactile": 1.0}, {})
    with pytest.raises(UserError, match="no entry for skills \\['insert'\\]"):
        select_from_importance(doc, ["s", "insert"])
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(UserError, match="--tolerance"):
            select_from_importance(doc, ["s"], bad)


def test_train_skills_plans_from_an_importance_file(
    root: Path, doc: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cmaskill.skills.selection import select_from_importance
    from cmaskill.skills.train_skills import TrainSkillsConfig, plan_skills

    path = tmp_path / "imp.json"
    path.write_text(json.dumps(doc))
    data = str(root / "demo.h5")
    cfg = TrainSkillsConfig(
        data=data, modalities="importance", importance=str(path), tolerance=0.05, total_steps=60
    )
    plans, _, _ = plan_skills(cfg)
    want = select_from_importance(doc, list(names.PRIMITIVES), 0.05)
    assert [p.modalities for p in plans] == [s.modalities for s in want]
    assert all(p.selection["measure"] == "importance" and p.selection["threshold"] == 0.05 for p in plans)
    args = ["train-skills", "--data", data, "--modalities", "importance", "--importance", str(path)]
    assert run([*args, "--total-steps", "60", "--plan"]) == 0
    assert "(importance)" in capsys.readouterr().out
    # measured on other data: refused
    other = write_demo_file(tmp_path / "other.h5", n_demos=5, modalities=MODS)
    assert run(["train-skills", "--data", str(other), *args[3:], "--plan"]) == 2
    assert "was measured on" in capsys.readouterr().err
    with pytest.raises(UserError, match="needs --importance"):
        TrainSkillsConfig(data=data, modalities="importance")


# ---- validation against retraining ----------------------------------------------------------------


def test_retrained_costs_come_from_the_runs_comparisons_and_validation_losses(tmp_path: Path) -> None:
    from cmaskill.importance import retrained_cost

    def skills_run(name: str, losses: dict[str, float]) -> Path:
        run = tmp_path / name
        run.mkdir()
        rows = [{"name": k, "skills_loss": v, "baseline_loss": 1.0} for k, v in losses.items()]
        (run / "skills.json").write_text(json.dumps({"comparison": {"skills": rows, "primitives": rows}}))
        return run

    full = skills_run("full", {"insert": 0.2, "screw": 0.1})
    blind = skills_run("blind", {"insert": 0.3, "screw": 0.1})
    assert retrained_cost(full, blind) == pytest.approx({"insert": 0.5, "screw": 0.0})
    for name, val in (("flat_all", 0.2), ("flat_blind", 0.25)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "done.json").write_text(json.dumps({"val_loss": val}))
    assert retrained_cost(tmp_path / "flat_all", tmp_path / "flat_blind") == pytest.approx({ALL: 0.25})
    with pytest.raises(UserError, match="neither"):
        retrained_cost(full, tmp_path)


def test_rank_agreement_with_retraining_per_group_and_pooled() -> None:
    from cmaskill.importance import group_measures, retraining_agreement

    mods = ["front_rgb", "wrist_rgb", "proprio"]
    skills, table = {}, {}
    for i, name in enumerate(["a", "b", "c", "d"]):
        # the cameras matter more from skill a to d; attention says the opposite
        skills[name] = {
            "shapley": {"front_rgb": 0.1 * i, "wrist_rgb": 0.1 * i, "proprio": 0.05},
            "masked_loss": dict.fromkeys(mods, 1.0),
            "attention": {"front_rgb": 0.4 - 0.1 * i, "wrist_rgb": 0.2, "proprio": 0.4 + 0.1 * i},
            "loss_all": 1.0,
            "loss_none": 2.0,
        }
        table[name] = {"proprio": 1.0 + 0.2 * i}
    doc = {"skills": skills, "coalition_loss": {"policy": table}}
    cams = ["front_rgb", "wrist_rgb"]
    assert group_measures(doc, "c", cams) == pytest.approx({"masked": 0.4, "shapley": 0.4, "attention": 0.4})
    retrained = {"cameras": {"a": 0.0, "b": 0.1, "c": 0.3, "d": 0.35}}
    agree = retraining_agreement(doc, retrained, {"cameras": cams})
    assert agree["per_group"]["cameras"] == pytest.approx({"masked": 1.0, "shapley": 1.0, "attention": -1.0})
    assert agree["pooled"] == agree["per_group"]["cameras"] and len(agree["pairs"]) == 4
    with pytest.raises(UserError, match="not among the groups"):
        retraining_agreement(doc, {"touch": {"a": 0.1}}, {"cameras": cams})


# ---- a train-skills run: each skill scored with its own policy ---------------------------------------


@pytest.fixture(scope="module")
def skills_run(root: Path) -> Path:
    from test_train_fakes import TINY_POLICY

    from cmaskill.skills.selector import SelectorConfig
    from cmaskill.skills.train_skills import TrainSkillsConfig, train_skills

    cfg = TrainSkillsConfig(
        data=str(root / "demo.h5"),
        out=str(root / "skills"),
        total_steps=12,
        batch_size=4,
        device="cpu",
        # "pad": the last primitive of these short demos lies within the dropped end windows
        train_options={
            "policy": TINY_POLICY,
            "eval_every": 0,
            "modality_dropout": 0.25,
            "end_windows": "pad",
        },
        selector=SelectorConfig(epochs=2, hidden=(16,), batch_size=32),
    )
    train_skills(cfg, progress=False)
    return root / "skills"


def test_a_skills_run_is_scored_skill_by_skill(skills_run: Path, root: Path, tmp_path: Path) -> None:
    out = tmp_path / "imp.json"
    args = ["importance", "--policy", str(skills_run), "--data", str(root / "demo.h5"), "--json", str(out)]
    assert run([*args, "--windows", "4", "--draws", "2"]) == 0
    doc = read_importance(out)
    assert doc["settings"]["per_skill_policies"] is True
    assert list(doc["skills"]) == list(doc["control"]) == [*names.PRIMITIVES, ALL]
    # the insert skill's loss with every modality is its own policy's on its windows
    insert = names.PRIMITIVES.index("insert")
    policy = DiffusionPolicy.load(next(skills_run.glob(f"skill_{insert}_*")))
    ds = WindowDataset(root / "demo.h5", list(MODS), mask="valid", obs_steps=2, horizon=16)
    idx = np.flatnonzero(ds.window_labels() == insert).tolist()
    batches = spaced_batches(Subset(ds, idx), 4)
    # the skills before it took one batch of noise seeds each, two draws per batch
    assert all(doc["windows"][n] <= 64 for n in names.PRIMITIVES[:insert])
    plain = window_losses(policy, batches, 2 * insert, 2).mean()
    assert doc["skills"]["insert"]["loss_all"] == pytest.approx(float(plain), rel=1e-6)


def test_a_skills_run_with_other_labels_is_refused(
    skills_run: Path, root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with h5py.File(root / "demo.h5", "r") as f:
        lengths = {d: f["data"][d]["actions"].shape[0] for d in f["data"]}
    seg = tmp_path / "seg.h5"
    labels = {d: (np.arange(n) * 2 // n).astype(np.int64) for d, n in lengths.items()}
    fp = dataset_fingerprint(root / "demo.h5")
    save_labels(
        seg, labels, source=str(root / "demo.h5"), source_fingerprint=fp, method="x", k=2, features="t"
    )
    args = ["importance", "--policy", str(skills_run), "--data", str(root / "demo.h5"), "--labels", str(seg)]
    assert run([*args, "--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "pass the --labels the run was trained with" in err
