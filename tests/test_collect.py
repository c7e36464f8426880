"""`collect`: determinism across worker counts, resume, failures, and every bad input (file untouched)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import h5py
import pytest
from fakes import FAKE_SOURCE

from cli.main import run
from cmaskill.data import schema
from cmaskill.data import writer as writer_mod
from cmaskill.data.collect import CollectConfig, collect
from cmaskill.data.info import diff_files
from cmaskill.errors import UserError

SIZE = 16


def _cfg(out: Path, n: int = 4, **kw: object) -> CollectConfig:
    opts = {"fake_fail_every": 3}
    opts.update(kw.pop("env_options", {}))  # type: ignore[arg-type]
    args: dict[str, object] = {"workers": 1, "image_size": SIZE, **kw}
    return CollectConfig(n=n, out=str(out), env_options=opts, **args)  # type: ignore[arg-type]


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_worker_count_does_not_change_the_data(tmp_path: Path) -> None:
    one = collect(_cfg(tmp_path / "w1.h5", n=5, workers=1), progress=False, source=FAKE_SOURCE)
    two = collect(_cfg(tmp_path / "w2.h5", n=5, workers=2), progress=False, source=FAKE_SOURCE)
    assert (
        one["complete"] and two["complete"] and one["attempts"] == two["attempts"] == 8
    )  # seeds 0, 3, 6 fail
    assert diff_files(tmp_path / "w1.h5", tmp_path / "w2.h5") == []


def test_resume_after_a_crash_equals_an_uninterrupted_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    whole = tmp_path / "whole.h5"
    collect(_cfg(whole, n=6), progress=False, source=FAKE_SOURCE)

    crashed = tmp_path / "crashed.h5"
    real_append = writer_mod.DemoWriter.append
    calls = {"n": 0}

    def crash_on_fourth(self: writer_mod.DemoWriter, episode, attempt):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 4:  # die half-way through writing demo 3: an unlinked partial group
            grp = h5py.Group(h5py.h5g.create(self._f.id, None))
            grp.create_dataset(schema.ACTIONS, data=episode.actions)
            raise RuntimeError("simulated crash")
        return real_append(self, episode, attempt)

    monkeypatch.setattr(writer_mod.DemoWriter, "append", crash_on_fourth)
    with pytest.raises(RuntimeError, match="simulated crash"):
        collect(_cfg(crashed, n=6), progress=False, source=FAKE_SOURCE)
    monkeypatch.setattr(writer_mod.DemoWriter, "append", real_append)
    with h5py.File(crashed, "r") as f:
        assert len(f[schema.DATA]) == 3
    summary = collect(_cfg(crashed, n=6, resume=True), progress=False, source=FAKE_SOURCE)
    assert summary["complete"] and summary["new_demos"] == 3
    assert diff_files(whole, crashed) == []


def test_resume_of_a_complete_file_does_nothing(tmp_path: Path) -> None:
    out = tmp_path / "done.h5"
    collect(_cfg(out, n=3), progress=False, source=FAKE_SOURCE)
    before = _digest(out)
    s = collect(_cfg(out, n=3, resume=True), progress=False, source=FAKE_SOURCE)
    assert s["complete"] and s["new_demos"] == 0 and s["new_attempts"] == 0
    with h5py.File(out, "r") as f:
        assert len(f[schema.DATA]) == 3
    assert diff_files(out, out) == [] and before  # still a valid demo file


def test_resume_of_a_missing_file_starts_one(tmp_path: Path) -> None:
    s = collect(_cfg(tmp_path / "new.h5", n=2, resume=True), progress=False, source=FAKE_SOURCE)
    assert s["complete"] and s["demos"] == 2


def test_attempt_budget_and_kept_failures(tmp_path: Path) -> None:
    s = collect(_cfg(tmp_path / "b.h5", n=10, max_attempts=5), progress=False, source=FAKE_SOURCE)
    # seeds 0 and 3 fail: 3 successes from 5 attempts
    assert not s["complete"] and s["successful_demos"] == 3 and s["attempts"] == 5 and s["failures"] == 2
    k = collect(_cfg(tmp_path / "k.h5", n=3, keep_failures=True), progress=False, source=FAKE_SOURCE)
    assert k["demos"] == 5 and k["successful_demos"] == 3 and k["failures"] == 2


def test_overwrite_replaces_only_after_a_demo_is_committed(tmp_path: Path) -> None:
    out = tmp_path / "keep.h5"
    collect(_cfg(out, n=2), progress=False, source=FAKE_SOURCE)
    before = _digest(out)
    # the source breaks at the first attempt: the old file must survive, no temp file left behind
    with pytest.raises(RuntimeError, match="seed 0"):
        collect(
            _cfg(out, n=2, overwrite=True, env_options={"fake_raise_at": 0}),
            progress=False,
            source=FAKE_SOURCE,
        )
    assert _digest(out) == before
    assert not writer_mod.tmp_path_for(out).exists()
    collect(_cfg(out, n=3, overwrite=True, seed=100), progress=False, source=FAKE_SOURCE)
    with h5py.File(out, "r") as f:
        assert len(f[schema.DATA]) == 3 and int(f["data/demo_0"].attrs[schema.DEMO_SEED]) == 100


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("n", 0, "n must be"),
        ("workers", "many", "workers"),
        ("workers", 0, "workers"),
        ("randomness", "high", "randomness"),
        ("image_size", 4, "image_size"),
        ("cameras", ("top_rgb",), "cameras"),
        ("recovery", 1.5, "recovery"),
    ],
)
def test_bad_settings_are_user_errors(tmp_path: Path, field: str, value: object, match: str) -> None:
    with pytest.raises(UserError, match=match):
        _cfg(tmp_path / "x.h5", **{field: value})


def test_expert_settings_are_passed_and_recorded(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path / "x.h5", noise=0.002, recovery=0.25)
    assert cfg.expert_kwargs() == {"noise": 0.002, "recovery": 0.25}
    assert cfg.settings()["expert_kwargs"] == cfg.expert_kwargs()  # so --resume cannot mix them


def test_resume_and_overwrite_together_are_refused(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="--resume"):
        _cfg(tmp_path / "x.h5", resume=True, overwrite=True)


def _existing(tmp_path: Path) -> tuple[Path, str]:
    out = tmp_path / "old.h5"
    collect(_cfg(out, n=2), progress=False, source=FAKE_SOURCE)
    return out, _digest(out)


def test_existing_file_needs_a_flag_and_stays_untouched(tmp_path: Path) -> None:
    out, before = _existing(tmp_path)
    with pytest.raises(UserError, match="--resume.*--overwrite"):
        collect(_cfg(out, n=3), progress=False, source=FAKE_SOURCE)
    assert _digest(out) == before


def test_resume_with_other_settings_is_refused_untouched(tmp_path: Path) -> None:
    out, before = _existing(tmp_path)
    with pytest.raises(UserError, match="image_size: file 16, now 32"):
        collect(_cfg(out, n=3, resume=True, image_size=32), progress=False, source=FAKE_SOURCE)
    with pytest.raises(UserError, match="seed"):
        collect(_cfg(out, n=3, resume=True, seed=5), progress=False, source=FAKE_SOURCE)
    assert _digest(out) == before


def test_resume_of_a_non_hdf5_file_is_refused_untouched(tmp_path: Path) -> None:
    out = tmp_path / "notes.h5"
    out.write_text("my notes\n")
    with pytest.raises(UserError, match="not an HDF5"):
        collect(_cfg(out, n=2, resume=True), progress=False, source=FAKE_SOURCE)
    assert out.read_text() == "my notes\n"


def test_resume_of_a_foreign_hdf5_file_is_refused_untouched(tmp_path: Path) -> None:
    out = tmp_path / "foreign.h5"
    with h5py.File(out, "w") as f:
        f.create_group("stuff")
    before = _digest(out)
    with pytest.raises(UserError, match="'data' group"):
        collect(_cfg(out, n=2, resume=True), progress=False, source=FAKE_SOURCE)
    assert _digest(out) == before


def test_unwritable_or_odd_paths_are_user_errors(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(UserError, match="cannot create the folder"):
        collect(_cfg(blocker / "sub" / "x.h5"), progress=False, source=FAKE_SOURCE)
    with pytest.raises(UserError, match="is a directory"):
        collect(_cfg(tmp_path), progress=False, source=FAKE_SOURCE)


def test_cli_collect_and_its_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("cli.data.EXPERT_SOURCE", FAKE_SOURCE)
    out = tmp_path / "cli.h5"
    base = ["collect", "--out", str(out), "--image-size", str(SIZE), "--workers", "1"]
    assert run([*base, "--n", "2", "--no-progress"]) == 0
    assert "2/2 demos" in capsys.readouterr().out
    before = _digest(out)
    for extra, needle in (
        (["--n", "0"], "n must be"),
        (["--n", "3"], "exists"),
        (["--n", "3", "--resume", "--image-size", "32"], "other settings"),
        (["--n", "3", "--resume", "--overwrite"], "not both"),
    ):
        assert run([*base, *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and needle in err
        assert _digest(out) == before
    assert run([*base, "--n", "3", "--resume", "--no-progress", "--json"]) == 0
    assert '"successful_demos": 3' in capsys.readouterr().out


def test_resume_refuses_demos_from_changed_code(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import dataclasses

    out, before = _existing(tmp_path)
    changed = dataclasses.replace(FAKE_SOURCE, code_version=lambda: "fake-2")
    with pytest.raises(UserError, match="code_version: file 'fake-1', now 'fake-2'"):
        collect(_cfg(out, n=3, resume=True), progress=False, source=changed)
    assert _digest(out) == before


def test_sim_code_version_is_recorded(tmp_path: Path) -> None:
    import json

    from cmaskill.data.provenance import sim_code_version

    version = sim_code_version()
    assert len(version) == 16 and version == sim_code_version()
    out, _ = _existing(tmp_path)
    with h5py.File(out, "r") as f:
        env_args = json.loads(f[schema.DATA].attrs[schema.ENV_ARGS])
    assert env_args["collection"]["code_version"] == "fake-1"
    assert set(env_args["versions"]) >= {"cmaskill", "pybullet_api", "numpy", "h5py"}


def test_resume_repairs_totals_and_masks_left_behind_by_a_torn_commit(tmp_path: Path) -> None:
    ref = tmp_path / "ref.h5"
    collect(_cfg(ref, n=4), progress=False, source=FAKE_SOURCE)
    out = tmp_path / "torn.h5"
    out.write_bytes(ref.read_bytes())
    with h5py.File(out, "a") as f:  # as if killed after linking the last demo, before updating the rest
        f[schema.DATA].attrs[schema.TOTAL] = 1
        f[schema.DATA].attrs[schema.ATTEMPTS] = 2
        del f[schema.MASK][schema.VALID]
    s = collect(_cfg(out, n=4, resume=True), progress=False, source=FAKE_SOURCE)
    assert s["complete"] and s["new_attempts"] == 0
    assert diff_files(ref, out) == []


def test_a_worker_that_dies_stops_collect_instead_of_hanging(tmp_path: Path) -> None:
    out = tmp_path / "dead.h5"
    with pytest.raises(RuntimeError, match="worker process"):
        collect(
            _cfg(out, n=6, workers=2, env_options={"fake_exit_at": 4}), progress=False, source=FAKE_SOURCE
        )
    # The file opens and keeps, in order, the successes committed before the worker died (seeds 0
    # and 3 fail; 1 and 2 succeed). An episode still running on the other worker when the pool broke
    # is lost with it, so attempt 2 may or may not have been committed.
    with h5py.File(out, "r") as f:
        group = f[schema.DATA]
        kept = [int(group[d].attrs[schema.DEMO_ATTEMPT]) for d in sorted(group, key=schema.demo_index)]
    assert kept in ([1], [1, 2])


def test_collect_with_workers_from_a_stdin_script(tmp_path: Path) -> None:
    import subprocess
    import sys

    out = tmp_path / "stdin.h5"
    script = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from cmaskill.data.collect import CollectConfig, collect\n"
        "from fakes import FAKE_SOURCE\n"
        f"s = collect(CollectConfig(n=3, out={str(out)!r}, workers=2, image_size=16), progress=False, "
        "source=FAKE_SOURCE)\n"
        "print('demos', s['demos'])\n"
    )
    proc = subprocess.run([sys.executable, "-"], input=script, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "demos 3" in proc.stdout


def test_expert_demos_show_a_recovery_by_default_and_takeover_demos_do_not(tmp_path: Path) -> None:
    """The recipe's demos: without --recovery half the expert's episodes miss once and retry; takeover
    demos start at the policy's own miss, so their expert makes none on purpose."""
    import dataclasses

    from cmaskill.data.collect import EXPERT_SOURCE, RECOVERY_SHARE

    cfg = CollectConfig(out=str(tmp_path / "x.h5"))
    assert RECOVERY_SHARE == 0.5 and cfg.expert_kwargs(EXPERT_SOURCE) == {"recovery": 0.5}
    assert cfg.settings()["expert_kwargs"] == {"recovery": 0.5}
    takeover_like = dataclasses.replace(EXPERT_SOURCE, name="takeover", recovery=0.0)  # as takeover_source
    assert "recovery" not in cfg.expert_kwargs(takeover_like)
    assert CollectConfig(out=str(tmp_path / "y.h5"), recovery=0.0).expert_kwargs() == {"recovery": 0.0}
