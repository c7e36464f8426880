"""`segment` end to end on a synthetic attention file, and the segment-label file contract."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from cmaskill.errors import UserError
from cmaskill.segment import io, methods
from cmaskill.segment.run import SegmentConfig, segment
from cmaskill.segment.synthetic import write_attention_file
from cmaskill_sim import names


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("seg")
    att = write_attention_file(str(d / "attention.h5"), n_demos=8, mean_len=25, emb_dim=128, seed=2)
    cfg = SegmentConfig(
        attention=att,
        k=6,
        out=str(d / "segments.h5"),
        figures=str(d / "fig"),
        select_ks=(4, 6, 8),
        tsne_points=300,
    )
    return segment(cfg), d, att


def test_table_covers_every_method_and_feature_set(run) -> None:
    res, d, _ = run
    pairs = {(r["method"], r["features"]) for r in res.rows}
    assert len(pairs) == len(methods.method_names()) * 4
    rows = list(csv.DictReader(open(d / "fig" / "segment_table.csv")))
    assert len(rows) == len(pairs) and "f1@50" in rows[0] and "boundary_recall" in rows[0]
    assert "| ordered | embedding |" in (d / "fig" / "segment_table.md").read_text()


def test_best_method_on_cma_features_meets_targets_and_beats_proprio(run) -> None:
    res, _, _ = run
    best = res.best
    assert best["features"] != "proprio"
    m = best["metrics"]
    assert m["mof"] >= 85 and m["edit"] >= 85 and m["f1@50"] >= 80, m
    assert best["beats_proprio"] is True
    assert best["matched_primitives"]["skill5"] == "screw"


def test_label_file_matches_contract(run) -> None:
    res, d, att = run
    labels = io.load_labels(d / "segments.h5")
    a = io.read_attention(att, fields=("primitive",))
    assert sorted(labels) == sorted(a.demos)
    for demo in a.demos:
        assert labels[demo].dtype == np.int64
        assert labels[demo].shape == a.arrays["primitive"][demo].shape
        assert labels[demo].min() >= 0 and labels[demo].max() < 6
    with h5py.File(d / "segments.h5", "r") as f:
        assert f.attrs["k"] == 6
        assert f.attrs["method"] == res.best["method"]
        assert f.attrs["features"] == res.best["features"]
        assert f.attrs["source"] == "synthetic.hdf5"


def test_screw_split_follows_gripper(run) -> None:
    res, _, _ = run
    split = {s["k"]: s for s in res.screw_split}
    s7 = split[7]
    # synthetic Screw frames carry a regrasp sub-state: k=7 should split Screw in two by gripper
    assert s7["n_main_clusters"] == 2
    assert s7["gripper_agreement"] > s7["gripper_majority"] + 0.2


def test_model_selection_and_figures(run) -> None:
    res, d, _ = run
    sel = res.model_selection
    assert [r["k"] for r in sel["rows"]] == [4, 6, 8]
    assert sel["best_elbow"] in (4, 6, 8)
    for f in ("tsne_embedding.png", "segments_ribbons.png", "segment_results.json"):
        assert (d / "fig" / f).stat().st_size > 0
    saved = json.loads((d / "fig" / "segment_results.json").read_text())
    assert saved["best"]["method"] == res.best["method"]


def test_single_method_and_feature(tmp_path, run) -> None:
    _, _, att = run
    res = segment(
        SegmentConfig(
            attention=att,
            k=3,
            features="proprio",
            method="changepoint",
            out=str(tmp_path / "s.h5"),
            select_ks=(),
            split_ks=(),
            tsne_points=0,
        )
    )
    assert [(r["method"], r["features"]) for r in res.rows] == [("changepoint", "proprio")]
    assert max(int(v.max()) for v in io.load_labels(tmp_path / "s.h5").values()) <= 2


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"k": 1}, "k=1"),
        ({"k": 10_000}, "shortest demo"),
        ({"method": "hmmm"}, "valid: kmeans"),
        ({"features": "pixels"}, "valid: embedding"),
    ],
)
def test_bad_input_is_user_error(tmp_path, run, kwargs, match) -> None:
    _, _, att = run
    with pytest.raises(UserError, match=match):
        segment(SegmentConfig(attention=att, out=str(tmp_path / "s.h5"), **kwargs))


def test_not_an_attention_file(tmp_path) -> None:
    bad = tmp_path / "x.h5"
    with h5py.File(bad, "w") as f:
        f["a"] = 1
    with pytest.raises(UserError, match="not an attention file"):
        segment(SegmentConfig(attention=str(bad)))
    with pytest.raises(UserError, match="does not exist"):
        segment(SegmentConfig(attention=str(tmp_path / "missing.h5")))


def _demo_file(path: Path, lengths: list[int], env: str = "a") -> Path:
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": env})
        for i, n in enumerate(lengths):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = n
            g["actions"] = np.zeros((n, names.ACTION_DIM), np.float32)
    return path


def test_label_file_of_other_dataset_is_refused(tmp_path) -> None:
    mine = _demo_file(tmp_path / "mine.hdf5", [5, 6])
    other = _demo_file(tmp_path / "other.hdf5", [5, 7])
    other_env = _demo_file(tmp_path / "other_env.hdf5", [5, 6], env="b")
    io.save_labels(
        tmp_path / "l.h5",
        {"demo_0": np.zeros(5), "demo_1": np.ones(6)},
        source=str(mine),
        source_fingerprint=io.dataset_fingerprint(mine),
        method="ordered",
        k=2,
        features="embedding",
    )
    assert set(io.load_labels(tmp_path / "l.h5", data_path=mine)) == {"demo_0", "demo_1"}
    for bad in (other, other_env):
        with pytest.raises(UserError, match="another dataset"):
            io.load_labels(tmp_path / "l.h5", data_path=bad)
    with pytest.raises(ValueError):
        io.save_labels(
            tmp_path / "bad.h5",
            {"demo_0": np.full(5, 3)},
            source="",
            source_fingerprint=None,
            method="x",
            k=2,
            features="f",
        )


def test_attention_file_of_other_dataset_is_refused(tmp_path, run) -> None:
    _, _, att = run
    data = _demo_file(tmp_path / "d.hdf5", [50, 60])
    with pytest.raises(UserError, match="another dataset"):
        segment(SegmentConfig(attention=att, data=str(data), out=str(tmp_path / "s.h5")))
