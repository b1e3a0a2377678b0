"""The ``mlc`` commands over a split's panoramas and layouts: ``align`` (the panoramas turned upright),
``predict`` (layouts and the floor plan of a split) and ``upgrade-registry`` (registered versions that are bare
checkpoints made MLflow models)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from flows.console import RegistryWorkdir, emit, load_model_or_exit, load_split_or_exit, model_label, progress_bar
from mlc.recipe import LAYOUT_AGGREGATE

REFINE_HEIGHTS_HELP = (
    "Re-estimate the written camera heights by multi-view consistency first (off by default: it helps heights a"
    " few percent off, and costs target rooms whose heights are right)."
)
# What mlc predict prints without --json, besides the number of rooms.
PREDICT_SUMMARY = ("frames", "layouts", "floor_plan_geojson", "floor_plan_svg", "building_glb", "horizonnet")


def align(
    data_dir: Annotated[Path, typer.Argument(help="Rooms in the MVL layout (registered 360 images).")],
    out: Annotated[
        Path, typer.Option(help="Folder for the upright copy: images, geometry, labels, scene list and the tilts.")
    ],
    split: Annotated[str, typer.Option(help="Which scene_list__<split>.json to read.")] = "training",
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Every panorama of a split turned upright: its pitch and roll found from its vertical lines and taken out, its
    yaw (and so its pose) kept; the tilts in OUT/alignment/<room>/part-0.parquet."""
    from mlc.align import align_split

    scenes = load_split_or_exit(data_dir, split)
    frames = sum(len(room.frames) for room in scenes.rooms.values())
    typer.echo(f"aligning {frames} frames of {len(scenes.rooms)} rooms into {out}", err=True)
    try:
        with progress_bar(frames, "align", "frame", as_json) as bar:
            result = align_split(scenes, out, progress=bar.update)
    except ValueError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from error
    for failure in result["failed_frames"]:
        typer.echo(f"frame {failure['frame']} set aside: {failure['reason']}", err=True)
    if result["not_estimated"]:
        typer.echo(f"{len(result['not_estimated'])} frames have too few vertical lines: written as they were", err=True)
    emit(result, as_json)


def predict(
    data_dir: Annotated[Path, typer.Argument(help="Rooms in the MVL layout (registered 360 images).")],
    out: Annotated[
        Path,
        typer.Option(help="Folder for the layouts table, the floor plan and the per-frame JSON (created if missing)."),
    ],
    checkpoint: Annotated[
        str | None, typer.Option(help="Model: a .pth file or models:/name@alias (default: the shipped model).")
    ] = None,
    split: Annotated[str, typer.Option(help="Which scene_list__<split>.json to read.")] = "training",
    aggregate: Annotated[
        str,
        typer.Option(
            help=(
                "The consensus whose votes make a room's footprint: median (the default, measured best:"
                " docs/experiments/floor-plans.md), mean, mode or ray_casting."
            )
        ),
    ] = LAYOUT_AGGREGATE,
    workdir: RegistryWorkdir = Path(".mlc"),
    refine_heights: Annotated[bool, typer.Option("--refine-heights", help=REFINE_HEIGHTS_HELP)] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Layouts of every frame and room of a split, and the split's floor plan (GeoJSON and SVG) in the world of its
    poses."""
    from mlc.predict import predict_split
    from mlc.pseudo_labels import AGGREGATES

    if aggregate not in AGGREGATES:
        raise typer.BadParameter(f"aggregate must be one of {', '.join(AGGREGATES)}", param_hint="--aggregate")
    scenes = load_split_or_exit(data_dir, split)
    path, model = load_model_or_exit(checkpoint, workdir)
    frames = sum(len(room.frames) for room in scenes.rooms.values())
    typer.echo(f"predicting {frames} frames of {len(scenes.rooms)} rooms with {path}", err=True)
    with progress_bar(frames, "predict", "frame", as_json) as bar:
        label = model_label(checkpoint, path, workdir)
        result = predict_split(scenes, model, path, label, aggregate, out, bar.update, refine_heights)
    for failure in result["failed_rooms"]:
        typer.echo(f"room {failure['room']} set aside: {failure['reason']}", err=True)
    typer.echo(f"floor plan: {result['floor_plan_svg']}; in 3D: {result['building_glb']}", err=True)
    readable = {"rooms": len(result["rooms"]), **{key: result[key] for key in PREDICT_SUMMARY}}
    emit(result if as_json else readable, as_json)


def upgrade_registry(
    model_name: Annotated[str, typer.Option(help="The registered model.")] = "room-layout",
    workdir: Annotated[
        Path,
        typer.Option(help="Work directory whose MLflow store holds the registry (unless MLFLOW_TRACKING_URI is set)."),
    ] = Path(".mlc"),
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Register again, as MLflow models, the versions that are bare checkpoint files; their aliases move to the new
    versions."""
    from flows.tracking import tracking_uri, upgrade_bare_versions

    upgraded = upgrade_bare_versions(tracking_uri(workdir), workdir.resolve(), model_name)
    for old, new in upgraded.items():
        typer.echo(f"version {old} -> version {new}", err=True)
    emit({"upgraded": upgraded}, as_json)
