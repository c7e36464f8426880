"""`cmaskill version`: the versions that matter when reporting a result."""

from __future__ import annotations

import typer

from cli.app import app


@app.command()
def version() -> None:
    """Print the versions of cmaskill, torch, pybullet and numpy."""
    import numpy
    import pybullet
    import torch  # slow to import: only this command pays for it

    import cmaskill

    typer.echo(
        f"cmaskill {cmaskill.__version__} | torch {torch.__version__} | "
        f"pybullet API {pybullet.getAPIVersion()} | numpy {numpy.__version__}"
    )
