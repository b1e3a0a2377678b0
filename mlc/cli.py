"""The ``mlc`` command line (DESIGN section 5b). Results go to stdout, logs to stderr."""

from __future__ import annotations

import json
import sys
from typing import Annotated

import typer

from mlc import __version__

app = typer.Typer(add_completion=False, no_args_is_help=True, help="360-MLC: adapt 360-degree room-layout models without labels.")


def emit(result: dict, as_json: bool) -> None:
    """Print a result: one JSON object with ``--json``, readable lines otherwise."""
    if as_json:
        sys.stdout.write(json.dumps(result) + "\n")
        return
    for key, value in result.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in value.items())
        typer.echo(f"{key}: {value}")


def version_callback(show: bool) -> None:
    if show:
        typer.echo(__version__)
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool, typer.Option("--version", callback=version_callback, is_eager=True, help="Print the version.")] = False,
) -> None:
    """360-MLC: adapt 360-degree room-layout models to new buildings without labels."""


@app.command()
def demo(
    views: Annotated[int, typer.Option(min=2, help="Cameras in the room.")] = 12,
    width: Annotated[int, typer.Option(min=8, help="Panorama width in columns.")] = 1024,
    noise: Annotated[float, typer.Option(min=0.0, help="Model error to simulate, radians.")] = 0.03,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Multi-view consistency on an analytic L-shaped room: pseudo-labels and H_MLC of a noisy model."""
    from mlc.demo import DemoConfig, consistency_demo

    typer.echo(f"L-shaped room, {views} views of {width} columns, model noise {noise} rad", err=True)
    emit(consistency_demo(DemoConfig(views=views, width=width, noise_rad=noise, seed=seed)), as_json)
