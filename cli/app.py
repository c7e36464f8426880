"""The Typer app that every command module registers on (see cli/main.py for the list)."""

from __future__ import annotations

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
