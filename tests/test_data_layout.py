"""The HDF5 demo layout: write -> read round trip, masks, robomimic-style reading, `info`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from fakes import FAKE_SOURCE, fake_episode

from cli.main import run
from cmaskill.data import schema
from cmaskill.data.collect import CollectConfig, collect
from cmaskill.data.info import describe, diff_files, format_description
from cmaskill.data.writer import split_masks
from cmaskill.errors import UserError
from cmaskill_sim import names

SIZE = 24


def _fake_cfg(out: Path, n: int = 5, **kw: object) -> CollectConfig:
    opts = {"fake_steps": None, "fake_fail_every": 4}
    opts.update(kw.pop("env_options", {}))  # type: ignore[arg-type]
    return CollectConfig(n=n, out=str(out), workers=1, image_size=SIZE, env_options=opts, **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("layout") / "demos.h5"
    summary = collect(_fake_cfg(out, n=5, keep_failures=True), progress=False, source=FAKE_SOURCE)
    assert summary["complete"]
    return out


def test_round_trip_shapes_dtypes_and_values(demo_file: Path) -> None:
    with h5py.File(demo_file, "r") as f:
        data = f[schema.DATA]
        demos = schema.sorted_demo_names(data.keys())
        assert demos == [f"demo_{i}" for i in range(len(demos))]
        total = 0
        for d in demos:
            g = data[d]
            ep = fake_episode(int(g.attrs[schema.DEMO_SEED]), {"image_size": SIZE, "fake_fail_every": 4}, {})
            n = int(g.attrs[schema.NUM_SAMPLES])
            total += n
            assert g[schema.ACTIONS].shape == (n, names.ACTION_DIM) and g[schema.ACTIONS].dtype == np.float32
            assert g[schema.REWARDS].shape == (n,) and g[schema.REWARDS].dtype == np.float32
            assert g[schema.DONES].dtype == np.uint8
            assert g[schema.STATES].dtype == np.float64 and g[schema.STATES].shape[0] == n
            assert g[schema.PRIMITIVE].dtype == np.int64
            assert json.loads(g[schema.PRIMITIVE].attrs["names"]) == list(names.PRIMITIVES)
            for cam in names.CAMERAS:
                img = g[schema.OBS][cam]
                assert img.shape == (n, SIZE, SIZE, 3) and img.dtype == np.uint8
                assert img.chunks == (1, SIZE, SIZE, 3) and img.compression == "gzip"
                np.testing.assert_array_equal(img[()], ep.obs[cam])
            assert g[schema.OBS][names.PROPRIO].shape == (n, names.PROPRIO_DIM)
            assert g[schema.OBS][names.TACTILE].shape == (n, names.TACTILE_DIM)
            assert g[schema.OBS][names.PARTS_POSES].shape == (n, names.PARTS_POSES_DIM)
            np.testing.assert_array_equal(g[schema.ACTIONS][()], ep.actions)
            np.testing.assert_array_equal(g[schema.STATES][()], ep.states)
            np.testing.assert_array_equal(g[schema.PRIMITIVE][()], ep.primitive)
            assert bool(g.attrs[schema.DEMO_SUCCESS]) == ep.success
        assert int(data.attrs[schema.TOTAL]) == total
        assert int(data.attrs[schema.FORMAT_VERSION_ATTR]) == schema.FORMAT_VERSION
        assert json.loads(data.attrs[schema.PRIMITIVE_NAMES]) == list(names.PRIMITIVES)
        assert "NOT normalised" in data.attrs[schema.ACTION_UNITS]
        env_args = json.loads(data.attrs[schema.ENV_ARGS])
        assert env_args["env_name"] == names.ENV_ID and env_args["type"] == schema.ROBOMIMIC_GYM_TYPE
        assert env_args["env_kwargs"]["image_size"] == SIZE
        # seeds 0 and 4 fail (fail_every 4): 5 successes need attempts 0..6, two failures kept
        assert int(data.attrs[schema.ATTEMPTS]) == 7 and int(data.attrs[schema.FAILURES]) == 2
        seeds = [int(data[d].attrs[schema.DEMO_SEED]) for d in demos]
        assert seeds == list(range(7))


def test_masks_split_successes_and_list_failures(demo_file: Path) -> None:
    with h5py.File(demo_file, "r") as f:
        masks = {k: [x.decode() for x in f[schema.MASK][k][()]] for k in f[schema.MASK]}
        assert f[schema.MASK][schema.TRAIN].dtype.kind == "S"  # robomimic: byte strings
        ok = [d for d in f[schema.DATA] if f[schema.DATA][d].attrs[schema.DEMO_SUCCESS]]
        bad = [d for d in f[schema.DATA] if not f[schema.DATA][d].attrs[schema.DEMO_SUCCESS]]
    assert sorted(masks[schema.TRAIN] + masks[schema.VALID]) == sorted(ok)
    assert not set(masks[schema.TRAIN]) & set(masks[schema.VALID])
    assert len(masks[schema.VALID]) == 1
    assert sorted(masks[schema.FAILED]) == sorted(bad) and len(bad) == 2


def test_split_masks_is_90_10_and_seeded() -> None:
    demos = [schema.demo_name(i) for i in range(50)]
    a = split_masks(demos, seed=0)
    assert len(a[schema.VALID]) == 5 and len(a[schema.TRAIN]) == 45
    assert split_masks(demos, seed=0) == a
    assert split_masks(demos, seed=1)[schema.VALID] != a[schema.VALID]
    assert split_masks(demos[:1], seed=0)[schema.VALID] == []
    assert len(split_masks(demos[:3], seed=0)[schema.VALID]) == 1


def test_readable_the_way_robomimic_reads(demo_file: Path) -> None:
    # the access pattern of robomimic's get_dataset_info: sorted demos, masks, env_args JSON, actions
    with h5py.File(demo_file, "r") as f:
        demos = sorted(f["data"].keys(), key=lambda k: int(k[5:]))
        filters = {k: [e.decode("utf-8") for e in np.array(f[f"mask/{k}"])] for k in f["mask"]}
        assert all(d in demos for names_ in filters.values() for d in names_)
        lengths = [f[f"data/{ep}"].attrs["num_samples"] for ep in demos]
        assert sum(lengths) == f["data"].attrs["total"]
        env_meta = json.loads(f["data"].attrs["env_args"])
        assert set(env_meta) >= {"env_name", "type", "env_kwargs"}
        obs_keys = list(f[f"data/{demos[0]}/obs"].keys())
        assert set(obs_keys) == set(schema.OBS_KEYS)
        actions = f[f"data/{demos[0]}/actions"][()]
        assert actions.ndim == 2


def test_describe_reports_keys_primitives_masks(demo_file: Path) -> None:
    desc = describe(demo_file)
    assert desc["demos"] == 7 and desc["successful_demos"] == 5 and desc["attempts"] == 7
    assert desc["keys"]["obs/front_rgb"] == {
        "shape": [SIZE, SIZE, 3],
        "dtype": "uint8",
        "demos": 7,
        "chunks": [1, SIZE, SIZE, 3],
        "compression": "gzip",
    }
    assert desc["keys"]["actions"]["shape"] == [names.ACTION_DIM]
    assert set(desc["primitives"]) == set(names.PRIMITIVES)
    steps = sum(p["steps"] for p in desc["primitives"].values())
    assert steps == desc["samples"]["total"]
    assert desc["masks"] == {schema.TRAIN: 4, schema.VALID: 1, schema.FAILED: 2}
    assert desc["env_args"]["env_name"] == names.ENV_ID
    assert desc["warnings"] == []
    text = format_description(desc)
    assert "obs/wrist_rgb" in text and "grip_move_leg" in text and "masks: train 4, valid 1, failed 2" in text
    json.dumps(desc)  # JSON-able


def test_describe_counts_recovery_demos(demo_file: Path, tmp_path: Path) -> None:
    assert describe(demo_file)["recovery_demos"] == 0
    path = tmp_path / "rec.h5"
    shutil.copy(demo_file, path)
    with h5py.File(path, "a") as f:  # as collect --recovery records a demo whose expert missed once
        f["data/demo_1"].attrs["info"] = json.dumps({"expert": {"insert_misses": 1, "insert_attempts": 2}})
    desc = describe(path)
    assert desc["recovery_demos"] == 1
    assert "recovery demos (a missed insertion, lifted and retried): 1" in format_description(desc)


def test_describe_a_file_with_only_some_keys(tmp_path: Path) -> None:
    path = tmp_path / "other.hdf5"
    with h5py.File(path, "w") as f:  # a minimal robomimic-style file from another tool
        for i, n in ((1, 7), (2, 5)):
            g = f.create_group(f"data/demo_{i}")
            g.attrs["num_samples"] = n
            g.create_dataset("actions", data=np.zeros((n, 7), np.float32))
            g.create_dataset("obs/agentview_image", data=np.zeros((n, 8, 8, 3), np.uint8))
        f["data/demo_2"].create_dataset("rewards", data=np.zeros(5))
    desc = describe(path)
    assert desc["demos"] == 2 and desc["samples"]["total"] == 12
    assert desc["keys"]["obs/agentview_image"]["shape"] == [8, 8, 3]
    assert desc["keys"]["rewards"]["demos"] == 1
    assert desc["primitives"] == {} and desc["masks"] == {} and desc["env_args"] is None
    assert any("rewards is in 1 of 2 demos" in w for w in desc["warnings"])
    assert "agentview_image" in format_description(desc)


def test_info_cli_json_and_text(demo_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["info", str(demo_file), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["demos"] == 7
    assert run(["info", str(demo_file)]) == 0
    assert "demos: 7" in capsys.readouterr().out


@pytest.mark.parametrize("kind", ["missing", "text", "no_data_group", "directory"])
def test_info_bad_files_are_one_line_errors(
    tmp_path: Path, kind: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "x.h5"
    if kind == "text":
        path.write_text("not hdf5\n")
    elif kind == "no_data_group":
        with h5py.File(path, "w") as f:
            f.create_group("mask")
    elif kind == "directory":
        path.mkdir()
    with pytest.raises(UserError):
        describe(path)
    capsys.readouterr()
    assert run(["info", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and str(path) in err


def test_diff_files_sees_a_changed_value(demo_file: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy.h5"
    copy.write_bytes(demo_file.read_bytes())
    assert diff_files(demo_file, copy) == []
    with h5py.File(copy, "a") as f:
        f["data/demo_1/actions"][3, 2] += 1.0
    assert diff_files(demo_file, copy) == ["data/demo_1/actions: data differs"]


def test_each_demo_records_its_source_and_info_counts_them(demo_file: Path, tmp_path: Path) -> None:
    """Demos carry the name of the collect source that made them; a demo written before demos
    recorded it counts as the expert's, or as a takeover when its info records one."""
    desc = describe(demo_file)
    assert desc["sources"] == {"fake": desc["demos"]}
    assert f"sources: fake {desc['demos']}" in format_description(desc)
    old = tmp_path / "old.h5"
    shutil.copy(demo_file, old)
    with h5py.File(old, "a") as f:
        for d in schema.sorted_demo_names(f["data"].keys()):
            del f["data"][d].attrs[schema.DEMO_SOURCE]
        f["data/demo_0"].attrs["info"] = json.dumps({"takeover": {"takeover_step": 3}})
    assert describe(old)["sources"] == {schema.SOURCE_EXPERT: desc["demos"] - 1, schema.SOURCE_TAKEOVER: 1}
