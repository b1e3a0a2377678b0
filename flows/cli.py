"""The ``mlc`` command line (architecture section 2; the commands: README). Results go to stdout, logs to stderr.

It lives in ``flows`` because ``mlc adapt`` runs the Prefect flow and ``models:/`` URIs resolve
through the MLflow registry; the library ``mlc`` never imports either (``tests/test_layering.py``).
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from flows.console import emit, progress_bar, read_split_or_exit
from flows.layout_commands import REFINE_HEIGHTS_HELP, align, predict, upgrade_registry
from flows.model_commands import evaluate, pretrain, scale, show
from mlc import __version__
from mlc.recipe import ADAPT_AGGREGATE, ADAPT_ANCHOR_DECAY, ADAPT_BATCH_SIZE, ADAPT_EPOCHS, ADAPT_LOSS

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help="360-MLC: adapt 360-degree room-layout models without labels."
)


def version_callback(show: bool) -> None:
    if show:
        typer.echo(__version__)
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool, typer.Option("--version", callback=version_callback, is_eager=True, help="Print the version.")
    ] = False,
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
    data_dir: Annotated[
        Path, typer.Argument(help="Folder in the MVL layout (img/, geometry_info/, scene_list__<split>.json).")
    ],
    split: Annotated[str, typer.Option(help="Which scene_list__<split>.json to read.")] = "training",
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Check every frame and room of a split; report valid frames per room and every rejection with its reason."""
    report = read_split_or_exit(data_dir, split).report()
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
    domain: Annotated[
        str,
        typer.Option(
            help=(
                "source (Manhattan, bright), target (non-Manhattan, cluttered, other light) or shifted (the next"
                " building of a target capture: bigger rooms, another style)."
            )
        ),
    ] = "source",
    rooms: Annotated[int, typer.Option(min=1, help="Rooms to generate.")] = 4,
    views: Annotated[int, typer.Option(min=2, help="Frames per room (at least 2: a room is multi-view).")] = 6,
    height: Annotated[int, typer.Option(min=8, help="Image rows (width = 2 x height).")] = 256,
    seed: Annotated[int, typer.Option(help="Random seed; the same seed gives the same data.")] = 0,
    split: Annotated[str, typer.Option(help="Name of the scene list to write: scene_list__<split>.json.")] = "training",
    pose_noise: Annotated[
        float, typer.Option(min=0.0, help="Std (m) of noise added to the written horizontal positions.")
    ] = 0.0,
    pose_scale: Annotated[
        float, typer.Option(min=1e-6, help="Factor applied to the written translations (up-to-scale poses).")
    ] = 1.0,
    pose_noise_fraction: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="Share of the frames whose positions get --pose-noise.")
    ] = 1.0,
    building: Annotated[
        bool,
        typer.Option(
            help=(
                "Place the rooms side by side as in one building (their footprints make a floor plan), not each on the"
                " origin."
            )
        ),
    ] = False,
    placement: Annotated[
        str, typer.Option(help="scattered (each frame anywhere in the room) or walk (frames along one walk).")
    ] = "scattered",
    clutter: Annotated[float, typer.Option(help="Share of the wall length to line with furniture (0-1).")] = 0.0,
    doorways: Annotated[
        int, typer.Option(min=0, help="Doorways or openings per room, the space beyond seen through them.")
    ] = 0,
    cam_h_error: Annotated[float, typer.Option(help="Relative std of the written camera heights (0.03: 3%).")] = 0.0,
    drift: Annotated[
        float, typer.Option(help="SLAM drift: std of each step's written displacement error, relative to the step.")
    ] = 0.0,
    drift_deg: Annotated[
        float, typer.Option(help="SLAM drift of the written heading, degrees per metre walked.")
    ] = 0.0,
    tilt: Annotated[
        float, typer.Option(help="Residual tilt: each image's pitch and roll up to this many degrees (poses upright).")
    ] = 0.0,
    preset: Annotated[
        str | None,
        typer.Option(
            help=(
                "real-capture: a walk, two doorways, 3% camera-height error, drift and 2 degrees of tilt (options"
                " given beside it win)."
            )
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Generate multi-view 360 rooms with exact poses and ground-truth layouts, or under real-capture conditions.

    Long because typer declares the command's options in its signature, one per line."""
    from mlc.scenes import DataDirError
    from mlc.synth.generate import SynthConfig, generate_dataset, refuse_repeated_rooms, with_preset

    if domain not in ("source", "target", "shifted"):
        raise typer.BadParameter("domain must be 'source', 'target' or 'shifted'", param_hint="--domain")
    try:
        conditions = {"placement": placement, "clutter": clutter, "doorways": doorways, "cam_h_error": cam_h_error}
        conditions |= {"drift": drift}
        conditions |= {"drift_deg": drift_deg, "tilt_deg": tilt}
        config = SynthConfig(
            domain=domain,
            rooms=rooms,
            views=views,
            height=height,
            seed=seed,
            split=split,
            pose_noise_m=pose_noise,
            pose_scale=pose_scale,
            pose_noise_fraction=pose_noise_fraction,
            building=building,
            **with_preset(conditions, preset),
        )
    except ValueError as error:
        raise typer.BadParameter(str(error)) from error
    try:  # another split of these rooms, or a scene list in out_dir that cannot be read (never overwritten)
        refuse_repeated_rooms(out_dir, config)
    except (ValueError, DataDirError) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from error
    with progress_bar(rooms * views, f"synth {domain}", "frame", as_json) as bar:
        scene_list = generate_dataset(out_dir, config, progress=lambda done: bar.update(done - bar.n))
    frames = sum(map(len, scene_list.values()))
    emit({"out_dir": str(out_dir), "split": split, "rooms": len(scene_list), "frames": frames}, as_json)


@app.command()
def adapt(
    data_dir: Annotated[Path, typer.Argument(help="Unlabelled rooms in the MVL layout (registered 360 images).")],
    checkpoint: Annotated[
        str | None, typer.Option(help="Model to adapt: a .pth file or models:/name@alias (default: the shipped model).")
    ] = None,
    split: Annotated[str, typer.Option(help="Which scene_list__<split>.json to adapt on.")] = "training",
    epochs: Annotated[
        int,
        typer.Option(
            min=0,
            help=(
                "Fine-tuning epochs per configuration (10 measured against 6: docs/experiments/selection-parts.md,"
                " part default_adapt)."
            ),
        ),
    ] = ADAPT_EPOCHS,
    lr: Annotated[
        list[float] | None,
        typer.Option(
            help=(
                "Learning rate; repeat for several fine-tunes, the label-free score picks among them (default 3e-4,"
                " measured: BENCHMARKS.md)."
            )
        ),
    ] = None,
    batch_size: Annotated[int, typer.Option(min=1)] = ADAPT_BATCH_SIZE,
    workdir: Annotated[
        Path, typer.Option(help="Where tables, caches, checkpoints and the embedded MLflow store live.")
    ] = Path(".mlc"),
    task_runner: Annotated[str, typer.Option(help="thread (this machine) or dask.")] = "thread",
    dask_address: Annotated[
        str | None,
        typer.Option(help="Scheduler of an existing Dask cluster, e.g. tcp://HOST:8786 (with --task-runner dask)."),
    ] = None,
    poses: Annotated[
        str | None,
        typer.Option(
            help=(
                "metric or up-to-scale (default: what the scene list declares); up-to-scale rooms get their scale"
                " recovered."
            )
        ),
    ] = None,
    aggregate: Annotated[
        str,
        typer.Option(
            help=(
                "How the multi-view votes make a pseudo-label: mode (the default, measured: BENCHMARKS.md), median (the"
                " paper's), mean, or ray_casting (the closest surface per ray: for occluded walls)."
            )
        ),
    ] = ADAPT_AGGREGATE,
    selection: Annotated[
        str | None,
        typer.Option(
            help=(
                "Label-free score that selects the epoch and learning rate: official, scale_free, density,"
                " vote_spread or free_space (default: the benchmark's winner, see BENCHMARKS.md)."
            )
        ),
    ] = None,
    rounds: Annotated[
        int,
        typer.Option(
            min=1,
            help=(
                "Self-training rounds: re-label with the selected model and fine-tune again, while the selection score"
                " improves (measured on dev seeds with free_space at 40 x 6 and 16 x 24 views: the score improved in"
                " every round, and 3 rounds of 3 epochs held out 3.3 and 1.1 points below one round of 10,"
                " docs/experiments/selection-parts.md, part rounds_free_space)."
            ),
        ),
    ] = 1,
    loss: Annotated[
        str,
        typer.Option(
            help=(
                "Fine-tuning loss: l1 (the default, measured: BENCHMARKS.md) or wbc (weighted by the pseudo-labels'"
                " uncertainty, the paper's)."
            )
        ),
    ] = ADAPT_LOSS,
    anchor_decay: Annotated[
        float,
        typer.Option(
            help=(
                "Pull the weights back towards the starting checkpoint's after every step, lr x this of the way"
                " (0, free, is the default; on dev, 30 kept 3.3 more points of held-out 2D IoU on walked, cluttered"
                " captures with doorways and cost clean captures 1.6 on the adapted rooms:"
                " docs/experiments/selection-parts.md, parts anchored and anchored_exact)."
            )
        ),
    ] = ADAPT_ANCHOR_DECAY,
    rooms_per_task: Annotated[
        int,
        typer.Option(
            min=1,
            help=(
                "Rooms per Prefect task of the per-room stages: fewer spread a small building over more workers, more"
                " cost less orchestration."
            ),
        ),
    ] = 16,
    align: Annotated[
        bool,
        typer.Option(
            help=(
                "Turn every panorama upright before the model reads it (its pitch and roll from its vertical lines;"
                " the yaw, so the poses, kept): --no-align for images rectified already."
            )
        ),
    ] = True,
    refine_heights: Annotated[bool, typer.Option("--refine-heights", help=REFINE_HEIGHTS_HELP)] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Run the Prefect flow `adapt`: pseudo-label, fine-tune, select without labels and register the winner in
    MLflow.

    Long because typer declares the command's options in its signature, one per line."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")  # no telemetry from an offline machine
    # Prefect's temporary server gets 20 s to start; its first start on a fresh machine (database
    # migrations on 2 busy cores) took longer once and failed the run.
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    from flows.arguments import UnusableWorkdir, check_arguments, writable_workdir
    from mlc.models.checkpoints import CheckpointError
    from mlc.scenes import DataDirError
    from mlc.selection import DEFAULT_SELECTION

    selection = selection or DEFAULT_SELECTION
    try:
        # Before a Prefect server or a Dask cluster starts, so that a mistake is one line and costs nothing.
        check_arguments(
            str(data_dir),
            split,
            task_runner=task_runner,
            poses=poses,
            aggregate=aggregate,
            selection=selection,
            rounds=rounds,
            loss=loss,
            learning_rates=lr or None,
            anchor_decay=anchor_decay,
            rooms_per_task=rooms_per_task,
        )
        writable_workdir(str(workdir))
    except (ValueError, DataDirError, UnusableWorkdir) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from error
    from flows.adapt import run_adapt

    try:
        with contextlib.redirect_stdout(sys.stderr):  # stdout carries the result alone; MLflow prints run links
            summary = run_adapt(
                task_runner,
                dask_address,
                data_dir=str(data_dir),
                checkpoint=checkpoint,
                split=split,
                epochs=epochs,
                learning_rates=lr or None,
                batch_size=batch_size,
                workdir=str(workdir),
                poses=poses,
                aggregate=aggregate,
                selection=selection,
                rounds=rounds,
                loss=loss,
                anchor_decay=anchor_decay,
                rooms_per_task=rooms_per_task,
                align=align,
                refine_heights=refine_heights,
            )
    except (DataDirError, CheckpointError, FileNotFoundError, UnusableWorkdir) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from error
    emit(summary, as_json)
    if summary["registered_version"] is None:
        raise typer.Exit(code=1)


for command in (pretrain, evaluate, show, scale, align, predict):
    app.command()(command)
app.command("upgrade-registry")(upgrade_registry)

if __name__ == "__main__":
    app()
