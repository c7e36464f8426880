"""`cmaskill segment` / `cmaskill attend` through the CLI: outputs, and bad input as one line + exit 2."""

from __future__ import annotations

import pytest

from cli.main import run
from cmaskill.segment import io
from cmaskill.segment.synthetic import write_attention_file


@pytest.fixture(scope="module")
def att_file(tmp_path_factory) -> str:
    d = tmp_path_factory.mktemp("cli")
    return write_attention_file(str(d / "attention.h5"), n_demos=5, mean_len=15, emb_dim=64, seed=1)


def test_segment_cli_writes_labels(att_file, tmp_path, capsys) -> None:
    out = tmp_path / "segments.h5"
    code = run(
        [
            "segment",
            "--attention",
            att_file,
            "--k",
            "6",
            "--method",
            "ordered,kmeans",
            "--features",
            "embedding,proprio",
            "--out",
            str(out),
            "--figures",
            str(tmp_path / "fig"),
            "--tsne-points",
            "0",
        ]
    )
    text = capsys.readouterr().out
    assert code == 0, text
    assert "best: ordered on embedding" in text and "MoF" in text
    assert len(io.load_labels(out)) == 5
    assert (tmp_path / "fig" / "segment_table.md").is_file()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--k", "1"], "k=1"),
        (["--k", "100000"], "shortest demo"),
        (["--method", "nope"], "ordered"),
        (["--features", "nope"], "embedding"),
    ],
)
def test_segment_cli_bad_input(att_file, tmp_path, capsys, args, needle) -> None:
    code = run(["segment", "--attention", att_file, "--out", str(tmp_path / "s.h5"), *args])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("error:") and needle in err and "\n" not in err


def test_segment_cli_missing_attention_file(tmp_path, capsys) -> None:
    assert run(["segment", "--attention", str(tmp_path / "none.h5")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_attend_cli_bad_policy(tmp_path, capsys) -> None:
    assert run(["attend", "--policy", str(tmp_path / "no_run"), "--data", str(tmp_path / "d.hdf5")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err
