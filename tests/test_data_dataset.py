"""WindowDataset: window indices and edge padding, filters, labels, masks, stats, DataLoader workers."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from cmaskill.data import schema
from cmaskill.data.dataset import WindowDataset
from cmaskill.data.episode import Episode
from cmaskill.data.writer import DemoWriter
from cmaskill_sim import names
from cmaskill_sim.errors import UserError

LENGTHS = (12, 20, 9, 15)
ALL = list(names.MODALITIES)


def _coded_episode(demo: int, n: int) -> Episode:
    """Every array encodes (demo, t) so a window's indices can be read back from its values."""
    t = np.arange(n, dtype=np.float32)
    img = np.zeros((n, 8, 8, 3), np.uint8)
    img[..., 0] = np.arange(n, dtype=np.uint8)[:, None, None]
    img[..., 1] = demo
    actions = np.zeros((n, names.ACTION_DIM), np.float32)
    actions[:, 0], actions[:, 1] = t, demo
    low = {
        k: np.tile(t[:, None], (1, d)).astype(np.float32)
        for k, d in ((names.PROPRIO, 16), (names.TACTILE, 38))
    }
    prim = (np.arange(n) * len(names.PRIMITIVES) // n).astype(np.int64)  # 0..5 in order
    return Episode(
        obs={
            names.FRONT_RGB: img,
            names.WRIST_RGB: img + 1,
            **low,
            names.PARTS_POSES: np.zeros((n, 35), np.float32),
        },
        actions=actions,
        rewards=np.zeros(n, np.float32),
        dones=np.zeros(n, np.uint8),
        states=np.zeros((n, 3)),
        primitive=prim,
        success=True,
        seed=demo,
    )


@pytest.fixture(scope="module")
def coded_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("windows") / "coded.h5"
    with DemoWriter.create(path, {"env_name": names.ENV_ID}, {"seed": 0}) as w:
        for i, n in enumerate(LENGTHS):
            w.append(_coded_episode(i, n), attempt=i)
    return path


def test_windows_pad_by_repetition_at_both_ends(coded_file: Path) -> None:
    ds = WindowDataset(coded_file, ALL, mask=None, obs_steps=2, horizon=16)
    assert len(ds) == sum(LENGTHS)
    n = LENGTHS[0]
    first = ds[0]
    assert first["t"].item() == 0 and first["demo_index"].item() == 0
    # obs steps t-1, t clamped at 0; actions t-1 .. t+14 clamped into [0, N-1]
    assert first["obs"][names.FRONT_RGB][:, 0, 0, 0].tolist() == [0, 0]
    assert first["obs"][names.PROPRIO][:, 0].tolist() == [0.0, 0.0]
    assert first["action"][:, 0].tolist() == [0, 0, *range(1, 12), 11, 11, 11][:16]
    last = ds[n - 1]
    assert last["t"].item() == n - 1
    assert last["obs"][names.WRIST_RGB][:, 0, 0, 0].tolist() == [n - 1, n]  # wrist = front + 1
    assert last["action"][:, 0].tolist() == [n - 2] + [n - 1] * 15
    mid = ds[5]
    assert mid["action"][:, 0].tolist() == [4, 5, 6, 7, 8, 9, 10, 11] + [11] * 8
    assert mid["obs"][names.TACTILE].shape == (2, names.TACTILE_DIM)


def test_skip_deliberate_drops_the_windows_that_execute_a_deliberate_step(tmp_path: Path) -> None:
    path = tmp_path / "deliberate.h5"
    n, marked = 30, np.zeros(30, np.uint8)
    marked[10:14] = 1  # steps 10-13: a mistake made on purpose
    with DemoWriter.create(path, {"env_name": names.ENV_ID}, {"seed": 0}) as w:
        w.append(_coded_episode(0, n), attempt=0)  # a demo without the dataset keeps every window
        ep = _coded_episode(1, n)
        ep.deliberate = marked
        w.append(ep, attempt=1)
    full = WindowDataset(path, [names.PROPRIO], mask=None)
    cut = WindowDataset(path, [names.PROPRIO], mask=None, skip_deliberate=8)
    steps = {(int(d), int(t)) for d, t in cut.steps}
    # in demo 1 the windows t = 3 .. 13 execute (t .. t+7) one of the marked steps; nothing else goes
    assert steps == {(d, t) for d, t in map(tuple, full.steps.tolist())} - {(1, t) for t in range(3, 14)}
    assert len(cut) == len(full) - 11
    with pytest.raises(UserError, match="skip_deliberate"):
        WindowDataset(path, [names.PROPRIO], mask=None, skip_deliberate=-1)


def test_end_margin_drops_the_windows_whose_executed_actions_are_padding(coded_file: Path) -> None:
    full = WindowDataset(coded_file, [names.PROPRIO], mask=None, obs_steps=2, horizon=16)
    cut = WindowDataset(coded_file, [names.PROPRIO], mask=None, obs_steps=2, horizon=16, end_margin=7)
    assert len(cut) == sum(max(0, n - 7) for n in LENGTHS)
    # every window kept is the same item as in the full dataset; its 8 executed actions
    # (t .. t+7, from index obs_steps-1) are recorded ones, never the repeated last action
    full_items = {(int(d), int(t)): k for k, (d, t) in enumerate(full.steps)}
    for k in range(len(cut)):
        item = cut[k]
        d, t = int(item["demo_index"]), int(item["t"])
        assert t + 7 <= LENGTHS[d] - 1
        assert torch.equal(item["action"], full[full_items[(d, t)]]["action"])
        assert item["action"][1:9, 0].tolist() == list(range(t, t + 8))
    # and no window past the margin survives in the longest demo either
    assert cut.steps[:, 1].max() < max(LENGTHS) - 7
    with pytest.raises(UserError, match="end_margin"):
        WindowDataset(coded_file, [names.PROPRIO], mask=None, end_margin=-1)


def test_item_types_and_shapes(coded_file: Path) -> None:
    ds = WindowDataset(coded_file, [names.FRONT_RGB, names.PROPRIO], mask=None, obs_steps=3, horizon=8)
    item = ds[LENGTHS[0] + 7]  # demo 1, t 7
    assert set(item["obs"]) == {names.FRONT_RGB, names.PROPRIO}
    assert item["obs"][names.FRONT_RGB].dtype == torch.uint8 and item["obs"][names.FRONT_RGB].shape == (
        3,
        8,
        8,
        3,
    )
    assert item["obs"][names.PROPRIO].dtype == torch.float32 and item["obs"][names.PROPRIO].shape == (3, 16)
    assert item["action"].dtype == torch.float32 and item["action"].shape == (8, names.ACTION_DIM)
    assert item["primitive"].dtype == torch.int64 and item["label"].dtype == torch.int64
    assert item["demo_index"].item() == 1 and item["t"].item() == 7
    assert item["obs"][names.FRONT_RGB][:, 0, 0, 1].tolist() == [1, 1, 1]  # all from demo 1
    assert item["action"][:, 0].tolist() == [5, 6, 7, 8, 9, 10, 11, 12]
    assert ds.shape_meta == {names.FRONT_RGB: (8, 8, 3), names.PROPRIO: (16,)}
    assert ds.env_args == {"env_name": names.ENV_ID}


def test_primitive_filter_and_external_labels(coded_file: Path) -> None:
    ds = WindowDataset(coded_file, [names.PROPRIO], mask=None, primitives=[5])
    assert len(ds) > 0 and all(ds[i]["primitive"].item() == 5 for i in range(len(ds)))
    full = WindowDataset(coded_file, [names.PROPRIO], mask=None)
    expected = sum(int((full.demo_labels(i) == 5).sum()) for i in range(len(LENGTHS)))
    assert len(ds) == expected
    # external labels: step parity; the subset keeps odd steps, label replaces the primitive
    labels = {schema.demo_name(i): np.arange(n) % 2 for i, n in enumerate(LENGTHS)}
    odd = WindowDataset(coded_file, [names.PROPRIO], mask=None, labels=labels, label_subset=[1])
    assert len(odd) == sum(n // 2 for n in LENGTHS)
    assert all(odd[i]["t"].item() % 2 == 1 and odd[i]["label"].item() == 1 for i in range(len(odd)))
    both = WindowDataset(
        coded_file, [names.PROPRIO], mask=None, labels=labels, label_subset=[1], primitives=[0]
    )
    assert all(both[i]["primitive"].item() == 0 and both[i]["t"].item() % 2 == 1 for i in range(len(both)))


def test_bad_labels_are_user_errors(coded_file: Path) -> None:
    labels = {schema.demo_name(i): np.zeros(n, np.int64) for i, n in enumerate(LENGTHS)}
    short = dict(labels, demo_2=np.zeros(3, np.int64))
    with pytest.raises(UserError, match="demo_2"):
        WindowDataset(coded_file, [names.PROPRIO], mask=None, labels=short)
    missing = {k: v for k, v in labels.items() if k != "demo_1"}
    with pytest.raises(UserError, match="demo_1"):
        WindowDataset(coded_file, [names.PROPRIO], mask=None, labels=missing)


def test_masks_select_demos(coded_file: Path) -> None:
    train = WindowDataset(coded_file, [names.PROPRIO], mask="train")
    valid = WindowDataset(coded_file, [names.PROPRIO], mask="valid")
    assert len(valid.demo_keys) == 1 and len(train.demo_keys) == 3
    assert not set(train.demo_keys) & set(valid.demo_keys)
    assert len(train) + len(valid) == sum(LENGTHS)
    lo, hi = valid.stats("action")
    assert lo.shape == (names.ACTION_DIM,)
    n_valid = LENGTHS[schema.demo_index(valid.demo_keys[0])]
    assert lo[0] == 0 and hi[0] == n_valid - 1  # stats cover only the selected demos


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"modalities": ["sonar"]}, "sonar"),
        ({"modalities": []}, "modalities"),
        ({"mask": "test"}, "test"),
        ({"obs_steps": 0}, "obs_steps"),
        ({"horizon": 1}, "horizon"),
    ],
)
def test_bad_arguments_are_user_errors(coded_file: Path, kwargs: dict, match: str) -> None:
    args = {"modalities": [names.PROPRIO], **kwargs}
    with pytest.raises(UserError, match=match):
        WindowDataset(coded_file, **args)


def test_stats_per_dimension(coded_file: Path) -> None:
    ds = WindowDataset(coded_file, ALL, mask=None)
    lo, hi = ds.stats(names.PROPRIO)
    assert lo.shape == (16,) and np.all(lo == 0) and np.all(hi == max(LENGTHS) - 1)
    lo, hi = ds.stats(names.FRONT_RGB)
    assert lo.shape == (8, 8, 3) and hi[0, 0, 0] == max(LENGTHS) - 1 and hi[0, 0, 1] == len(LENGTHS) - 1


def test_dataloader_workers_read_the_same_windows(coded_file: Path) -> None:
    ds = WindowDataset(coded_file, ALL, mask=None, horizon=4)
    _ = ds[3]  # opens a handle in this process; it must not travel to the workers
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._file is None
    batches = list(DataLoader(ds, batch_size=16, num_workers=2, shuffle=False))
    got = torch.cat([b["obs"][names.FRONT_RGB] for b in batches])
    want = torch.stack([ds[i]["obs"][names.FRONT_RGB] for i in range(len(ds))])
    assert torch.equal(got, want)
    assert torch.equal(
        torch.cat([b["action"] for b in batches]), torch.stack([ds[i]["action"] for i in range(len(ds))])
    )


def test_images_in_memory_give_the_same_items_as_reading_the_file(
    coded_file: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from_file = WindowDataset(coded_file, ALL, mask=None, images_in_memory=False)
    in_memory = WindowDataset(coded_file, ALL, mask=None, images_in_memory=True)
    assert not from_file._images and set(in_memory._images) == {names.FRONT_RGB, names.WRIST_RGB}
    for i in range(len(from_file)):
        a, b = from_file[i], in_memory[i]
        for m in ALL:
            assert torch.equal(a["obs"][m], b["obs"][m]), (i, m)
    # the default holds images in memory while they fit the budget, and reads the file beyond it
    assert WindowDataset(coded_file, ALL, mask=None)._images
    monkeypatch.setattr("cmaskill.data.dataset.IMAGE_MEMORY_BUDGET", 100)
    assert not WindowDataset(coded_file, ALL, mask=None)._images
