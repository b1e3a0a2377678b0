"""The ``mlc`` command line (DESIGN section 5b). Results go to stdout, logs to stderr."""

from __future__ import annotations

import json
import sys
from pathlib import Path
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


@app.command()
def validate(
    data_dir: Annotated[Path, typer.Argument(help="Folder in the MVL layout (img/, geometry_info/, scene_list__<split>.json).")],
    split: Annotated[str, typer.Option(help="Which scene_list__<split>.json to read.")] = "training",
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Check every frame and room of a split; report valid frames per room and every rejection with its reason."""
    from mlc.scenes import DataDirError, load_split

    try:
        scenes = load_split(data_dir, split)
    except DataDirError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from error
    report = scenes.report()
    if as_json:
        emit(report, as_json=True)
        return
    frames = sum(report["rooms"].values())
    typer.echo(f"{len(report['rooms'])} valid rooms, {frames} valid frames, {len(report['rejected'])} rejected")
    for room, count in report["rooms"].items():
        typer.echo(f"  ok        {room}: {count} frames")
    for rejection in report["rejected"]:
        typer.echo(f"  rejected  {rejection['path']}: {rejection['reason']}")


@app.command()
def synth(
    out_dir: Annotated[Path, typer.Argument(help="Folder to write the MVL layout into (created if missing).")],
    domain: Annotated[str, typer.Option(help="source (Manhattan, bright) or target (non-Manhattan, cluttered, other light).")] = "source",
    rooms: Annotated[int, typer.Option(min=1, help="Rooms to generate.")] = 4,
    views: Annotated[int, typer.Option(min=1, help="Frames per room.")] = 6,
    height: Annotated[int, typer.Option(min=8, help="Image rows (width = 2 x height).")] = 256,
    seed: Annotated[int, typer.Option(help="Random seed; the same seed gives the same data.")] = 0,
    split: Annotated[str, typer.Option(help="Name of the scene list to write: scene_list__<split>.json.")] = "training",
    pose_noise: Annotated[float, typer.Option(min=0.0, help="Std (m) of noise added to the written horizontal positions.")] = 0.0,
    pose_scale: Annotated[float, typer.Option(min=1e-6, help="Factor applied to the written translations (up-to-scale poses).")] = 1.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Generate multi-view 360 rooms with exact poses and ground-truth layouts."""
    from tqdm import tqdm

    from mlc.synth.generate import SynthConfig, generate_dataset

    if domain not in ("source", "target"):
        raise typer.BadParameter("domain must be 'source' or 'target'", param_hint="--domain")
    try:
        config = SynthConfig(domain=domain, rooms=rooms, views=views, height=height, seed=seed, split=split, pose_noise_m=pose_noise, pose_scale=pose_scale)
    except ValueError as error:
        raise typer.BadParameter(str(error)) from error
    with tqdm(total=rooms * views, desc=f"synth {domain}", unit="frame", disable=as_json or not sys.stderr.isatty()) as bar:
        scene_list = generate_dataset(out_dir, config, progress=lambda done: bar.update(done - bar.n))
    result = {"out_dir": str(out_dir), "split": split, "rooms": len(scene_list), "frames": sum(map(len, scene_list.values()))}
    emit(result, as_json)
