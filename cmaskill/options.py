"""Config fields that document the CLI option setting them: ``helped(default, help=...)`` is a
dataclass ``field`` whose ``metadata["help"]`` is that option's help text (cli.app.option reads it)."""

from __future__ import annotations

import dataclasses
from typing import Any


def helped(default: Any = dataclasses.MISSING, *, help: str, **kwargs: Any) -> Any:  # noqa: A002
    """A dataclass field with ``help`` in its metadata (no ``default``: a required field)."""
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata={"help": help}, **kwargs)
    return dataclasses.field(default=default, metadata={"help": help}, **kwargs)
