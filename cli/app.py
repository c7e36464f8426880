"""The Typer app that every command module registers on (see cli/main.py for the list)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import typer

app = typer.Typer(
    name="cmaskill",
    help="Modality selection and skill segmentation via Cross-Modality Attention (one-leg assembly).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def split_list(value: str) -> tuple[str, ...]:
    """A comma-list option ("a, b,") as its non-empty items."""
    return tuple(v.strip() for v in value.split(",") if v.strip())


@app.callback()
def _root() -> None:
    """cmaskill: collect -> train -> attend -> segment -> train-skills -> rollout (see README)."""


def _field_help_and_default(config: type, name: str) -> tuple[str, Any]:
    field = {f.name: f for f in dataclasses.fields(config)}[name]
    help_text = field.metadata.get("help")
    if not help_text:
        raise TypeError(f"{config.__name__}.{name} has no metadata['help'] for its CLI option")
    if field.default is not dataclasses.MISSING:
        return help_text, field.default
    if field.default_factory is not dataclasses.MISSING:
        return help_text, field.default_factory()
    return help_text, ...


def argument(config: type, name: str, **kwargs: Any) -> Any:
    """A ``typer.Argument`` for field ``name`` of ``config``, with the field's help (see ``option``)."""
    help_text, default = _field_help_and_default(config, name)
    return typer.Argument(default, help=help_text, **kwargs)


def option(
    config: type,
    name: str,
    *param_decls: str,
    to_cli: Callable[[Any], Any] | None = None,
    default: Any = dataclasses.MISSING,
    **kwargs: Any,
) -> Any:
    """A ``typer.Option`` for field ``name`` of the dataclass ``config``: its help is the field's
    ``metadata["help"]`` and its default the field's default (``to_cli`` turns a default into its
    command-line form, e.g. a tuple into a comma list). A field without a default is a required option,
    unless ``default`` gives the option one (e.g. None: an optional flag that enables the feature).
    The option and the field therefore cannot drift apart, nor docs/cli.md, which is made from them."""
    help_text, field_default = _field_help_and_default(config, name)
    if default is dataclasses.MISSING:
        default = field_default
    if to_cli is not None and default not in (..., None):
        default = to_cli(default)
    return typer.Option(default, *param_decls, help=help_text, **kwargs)
