"""What the sources that run a learned policy share: the policy spec of a run dir, and their settings
read back from a file's recorded ones."""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

from cmaskill.episodes import PolicySpec
from cmaskill.errors import UserError
from cmaskill.rollout import policy_spec_from_arg
from cmaskill.skills.hierarchical import MANIFEST_FILE

T = TypeVar("T")


def is_hierarchy(run: str | Path) -> bool:
    """True for a `train-skills` run dir (it holds the manifest), False for a `cmaskill train` run."""
    return (Path(run) / MANIFEST_FILE).is_file()


def run_spec(run: str | Path) -> PolicySpec:
    """The runner spec of run ``run``: a flat checkpoint, or a skills run as a hierarchy."""
    return policy_spec_from_arg(str(run), hierarchical=is_hierarchy(run))


def settings_from_dict(cls: type[T], settings: dict[str, Any], what: str) -> T:
    """``cls(**settings)`` (e.g. from a file's recorded settings); UserError for an unknown field."""
    try:
        return cls(**settings)
    except TypeError as exc:
        raise UserError(f"bad {what} settings {settings}: {exc}") from None
