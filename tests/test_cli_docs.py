"""docs/cli.md is the option reference generated from the command line, and the options take their
help and defaults from the config fields they set."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from cli.app import option
from cli.docs import reference
from cmaskill.data.collect import CollectConfig
from cmaskill.options import helped
from cmaskill.rollout import RolloutConfig

DOCS = Path(__file__).resolve().parents[1] / "docs" / "cli.md"


def test_the_committed_reference_is_the_generated_one() -> None:
    assert DOCS.read_text() == reference(), "docs/cli.md is stale: run `python -m cli.docs > docs/cli.md`"


def test_the_reference_shows_the_config_fields_help_and_defaults() -> None:
    text = reference()
    n = {f.name: f for f in dataclasses.fields(CollectConfig)}["n"]
    assert f"| `--n` | {n.metadata['help']} | `{n.default}` |" in text
    episodes = {f.name: f for f in dataclasses.fields(RolloutConfig)}["episodes"]
    assert f"| `--episodes` | {episodes.metadata['help']} | `{episodes.default}` |" in text


def test_an_option_needs_its_fields_help() -> None:
    @dataclasses.dataclass
    class Config:
        documented: int = helped(3, help="Three.")
        bare: int = 4

    made = option(Config, "documented")
    assert made.default == 3 and made.help == "Three."
    with pytest.raises(TypeError, match="Config.bare has no"):
        option(Config, "bare")
