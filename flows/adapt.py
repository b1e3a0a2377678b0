"""The Prefect flow ``adapt``: ingest -> align -> infer -> pseudo-label -> fine-tune -> score -> register -> layouts.

The per-room stages run in tasks of ``rooms_per_task`` rooms, fine-tune in one task per
configuration, all fanned out with ``.submit`` and (register excepted) cached across flow runs
on the content hash of what they read, room by room (architecture sections 7, 8): ingest on the room's file
bytes, align on them too (an unchanged image is not turned upright again), infer on the upright images and the
checkpoint bytes, pseudo-label on that and the poses, fine-tune on all of it and its settings, score on the
checkpoints. A re-run with nothing new
computes nothing; a new room computes its own ingest, infer and pseudo-label rows (and the
fine-tune, whose data changed). Transient errors (I/O, a tracking
server that does not answer) retry with backoff; a room that fails validation is reported and
set aside, never retried, and does not fail the run. The tasks and their declaration
(``STAGES``) are in :mod:`flows.stages`, their cache keys in :mod:`flows.keys`.

Selection (of the epoch, the learning rate and the round) uses one configured label-free score
(:mod:`mlc.selection`); the official H_MLC is computed and logged beside it. With ``rounds``
above 1, infer -> pseudo-label -> fine-tune repeat from the last round's selected checkpoint
(into ``rounds/<k>/tables`` of the capture's folder, cached on that checkpoint's bytes) while the selection
score improves; scoring and registration then cover every round.

Results and cache records live under the work directory, next to the fine-tuning checkpoints and
the embedded MLflow store; what a run derives from its capture folder (the Parquet tables, the
floor plan) lives in that folder's own place in it (:func:`flows.keys.capture_folder`). Runs over
one work directory take turns (:mod:`flows.work_turns`).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger
from prefect.runtime import flow_run
from prefect.task_runners import ThreadPoolTaskRunner

from flows import keys, tracking
from flows.arguments import TASK_RUNNERS, check_arguments, check_choice, writable_workdir
from flows.flow_run import FlowRun
from flows.keys import digest
from flows.records import FineTune, RunRooms
from flows.run_summary import finish
from flows.tasking import ROOMS_PER_TASK
from flows.watch import record_adapted
from flows.work_turns import work_turn
from mlc.models.checkpoints import file_sha256, resolve_checkpoint
from mlc.scenes.fingerprints import room_stamp
from mlc.scenes.mvl import read_scene_list, read_scene_metadata
from mlc.selection import DEFAULT_SELECTION
from mlc.training.rounds import lowest_selection_score, self_training_rounds
from mlc.training.self_training import ADAPT_LEARNING_RATES, ADAPT_RECIPE, SelfTrainingConfig


@flow(name="adapt", log_prints=True)
def adapt(
    data_dir: str,
    checkpoint: str | None = None,
    split: str = "training",
    epochs: int = ADAPT_RECIPE.epochs,
    learning_rates: list[float] | None = None,
    batch_size: int = ADAPT_RECIPE.batch_size,
    aggregate: str = ADAPT_RECIPE.aggregate,
    std_floor: float = ADAPT_RECIPE.std_floor,
    workdir: str = ".mlc",
    model_name: str = tracking.MODEL_NAME,
    poses: str | None = None,
    selection: str = DEFAULT_SELECTION,
    rounds: int = 1,
    loss: str = ADAPT_RECIPE.loss,
    anchor_decay: float = ADAPT_RECIPE.anchor_decay,
    rooms_per_task: int = ROOMS_PER_TASK,
    align: bool = True,
    refine_heights: bool = False,
) -> dict:
    """Adapt a layout model to the rooms of ``data_dir`` without labels; register the checkpoint of lowest
    selection score.

    ``checkpoint``: a ``.pth`` path or ``models:/name@alias`` (default: the shipped checkpoint).
    Defaults: ``mlc.training.self_training.ADAPT_RECIPE``, the measured recipe.
    ``learning_rates``: one fine-tune per rate, taking turns (default ``ADAPT_LEARNING_RATES``: 3e-4);
    the winner is the lowest ``selection`` score (:mod:`mlc.selection`) over all of their
    epochs; the official H_MLC is computed and reported beside it. ``rounds``: self-training
    rounds; each after the first re-labels the rooms with the last round's selected checkpoint
    and fine-tunes it again, and the rounds stop when the selection score stops improving.
    ``poses``: ``metric`` or ``up-to-scale`` (default: what the scene list's metadata declares);
    the scale of an up-to-scale room (and of one whose frames give no ``cam_h``) is recovered
    from the boundaries before its pseudo-labels. ``loss``: ``wbc`` (weighted by the pseudo-labels'
    std, the paper's) or ``l1``. ``anchor_decay``: every step pulls the weights back towards those
    the fine-tune (each round's) started from (``SelfTrainingConfig.anchor_decay``; 0, free, by
    default). ``rooms_per_task``: rooms per task of the per-room stages
    (:data:`flows.tasking.ROOMS_PER_TASK`). ``align``: turn every panorama upright first (its pitch and roll from its
    vertical lines, :mod:`mlc.upright`; the yaw and so the poses kept), into the capture's folder of the work
    directory, and read that copy from then on. ``refine_heights``: the pseudo-labels and layouts lift the
    boundaries with camera heights re-estimated by multi-view consistency (:mod:`mlc.camera_heights`; off by
    default, as in ``mlc predict``). Returns the JSON summary of ``mlc adapt``.

    Long because it is the pipeline: its stages in order, each one call, between the argument checks and the
    summary."""
    check_arguments(  # before waiting for a turn: a mistake fails at once
        data_dir,
        split,
        poses=poses,
        aggregate=aggregate,
        selection=selection,
        rounds=rounds,
        loss=loss,
        learning_rates=learning_rates,
        anchor_decay=anchor_decay,
        rooms_per_task=rooms_per_task,
    )
    configs = [
        replace(
            ADAPT_RECIPE,
            lr=lr,
            epochs=epochs,
            batch_size=batch_size,
            aggregate=aggregate,
            std_floor=std_floor,
            selection=selection,
            loss=loss,
            anchor_decay=anchor_decay,
        )
        for lr in learning_rates or ADAPT_LEARNING_RATES
    ]
    work = writable_workdir(workdir)
    uri = tracking.tracking_uri(work)
    run = FlowRun(
        data=str(Path(data_dir).resolve()),
        split=split,
        work=work,
        uri=uri,
        experiment=tracking.experiment_id(uri, work),
        aggregate=aggregate,
        rooms_per_task=rooms_per_task,
        upright=align,
        refine_heights=refine_heights,
    )
    with work_turn(work, f"flow run {flow_run.id} ({run.data}, {split})", waiting_for_turn):
        return adapt_in_turn(run, checkpoint, poses, configs, rounds, model_name)


def waiting_for_turn(holder: dict, waited: float) -> None:
    get_run_logger().info(
        "waiting for the work directory's turn (%.0f s so far): %s holds it (pid %s on %s)",
        waited,
        holder.get("who", "another run"),
        holder.get("pid", "?"),
        holder.get("host", "?"),
    )


def adapt_in_turn(
    run: FlowRun,
    checkpoint: str | None,
    poses: str | None,
    configs: list[SelfTrainingConfig],
    rounds: int,
    model_name: str,
) -> dict:
    """The stages of one run, in order, once it holds the work directory's turn; the JSON summary. The rooms and the
    checkpoint (``models:/...@champion`` included) are read only now: a run that waited sees every room that arrived
    meanwhile, and the champion as the run before it left it.

    Long because it is the pipeline: its stages in order, each one call, and the summary between them."""
    split, selection, uri = run.split, configs[0].selection, run.uri
    scenes = read_scene_list(Path(run.data), split)
    # The watcher's stamps of the rooms as this run is about to read them: a room that changes after this is new.
    run.stamps = {room: room_stamp(Path(run.data), names) for room, names in scenes.items()}
    parent = local_checkpoint(checkpoint, uri, run.work)
    parent_sha = file_sha256(parent)
    up_to_scale = (poses or read_scene_metadata(Path(run.data), split)["poses"]) == "up-to-scale"
    if abandoned := tracking.close_abandoned_runs(uri, run.experiment, run.work):
        get_run_logger().warning("fine-tune runs left RUNNING by a process that died, now KILLED: %s", abandoned)
    get_run_logger().info(
        "%d rooms in %s (split %s, %s poses); checkpoint %s",
        len(scenes),
        run.data,
        split,
        "up-to-scale" if up_to_scale else "metric",
        parent,
    )

    ingested = run.ingest(scenes, up_to_scale)
    if run.upright:
        ingested = run.align()
    inferred = run.infer(parent, parent_sha, run.tables, ingested)
    scales = run.scales(inferred, parent_sha)
    rooms = {room: ingested[room].frames for room in sorted(run.pseudo_label(parent_sha, run.tables, scales))}
    summary: dict[str, Any] = {
        "run_id": None,
        "experiment_id": run.experiment,
        "flow_run_id": str(flow_run.id),
        "selected_epoch": None,
        "h_mlc": None,
        "selection": selection,
        "selection_score": None,
        "registered_version": None,
        "champion_version": tracking.champion_version(uri, model_name),
    }
    if to_scale := sorted(room for room in inferred if ingested[room].up_to_scale):
        summary["scales"] = {room: scales.get(room) for room in to_scale}  # None: unscalable, set aside
    scales = {room: scales[room] for room in rooms}
    if not rooms:
        get_run_logger().error("no room could be used; nothing to fine-tune")
        return finish(summary, run)

    data_key = keys.data_key(
        ((room, ingested[room].images_key, ingested[room].poses_key, scales[room]) for room in rooms),
        parent_sha,
        run.aggregate,
        run.refine_heights,
    )
    adapted = RunRooms(run.data, split, rooms, scales, run.frames_dir)
    finished_rounds, pseudo_label_sources = adapt_rounds(run, adapted, parent, data_key, configs, rounds)
    fine_tunes = [fine_tune for runs in finished_rounds for fine_tune in runs]
    if not fine_tunes:
        get_run_logger().error("every fine-tune failed")
        return finish(summary, run)
    run.score(rooms, fine_tunes, pseudo_label_sources)
    winner = lowest_selection_score(fine_tunes)
    summary["rounds"] = [
        {
            "round": best.round_number,
            "selection_score": best.selected["selection_score"],
            "h_mlc": best.selected["h_mlc"],
            "selected_epoch": best.selected_epoch,
            "lr": best.lr,
            "run_id": best.run_id,
        }
        for best in map(lowest_selection_score, finished_rounds)
    ]
    summary.update(
        run_id=winner.run_id,
        selected_epoch=winner.selected_epoch,
        h_mlc=winner.selected["h_mlc"],
        selection_score=winner.selected["selection_score"],
        lr=winner.lr,
        round=winner.round_number,
    )
    summary.update(publish(run, adapted, winner, fine_tunes, parent, parent_sha, data_key, model_name))
    if summary.get("registered_version") is not None:
        summary["data_key"] = data_key
        record_adapted(run.work, Path(run.data), split, room_outcomes(run, rooms, str(flow_run.id)))
    return finish(summary, run)


def room_outcomes(run: FlowRun, adapted: dict, flow_run_id: str) -> dict[str, dict]:
    """What a completed run did with each room it read, under the stamp it read it with (for the watcher): adapted,
    or set aside with the reason."""
    return {
        room: {"stamp": stamp, "flow_run": flow_run_id}
        | (
            {"status": "adapted"}
            if room in adapted
            else {"status": "set aside", "reason": run.progress.failed_rooms.get(room, "not adapted")}
        )
        for room, stamp in run.stamps.items()
    }


def publish(
    run: FlowRun,
    rooms: RunRooms,
    winner: FineTune,
    fine_tunes: list[FineTune],
    parent: Path,
    parent_sha: str,
    data_key: str,
    model_name: str,
) -> dict:
    """Register the winner, lay out every room with it and draw the pictures; the summary's entries
    for them. Nothing more when the registration failed (most likely the tracking server): the next run does it."""
    registered = run.register(rooms, winner, parent, parent_sha, data_key, model_name)
    if registered is None:
        return {}
    floor_plan = run.layouts(rooms, winner, f"{model_name} version {registered['registered_version']}", data_key)
    return {
        **{
            key: registered[key]
            for key in ("registered_version", "champion_version", "champion_moved", "previous_champion_score")
        },
        "layouts": str(Path(run.tables) / "layouts"),
        "floor_plan": floor_plan,
        "pictures": run.pictures(rooms, winner, fine_tunes, data_key),
    }


def adapt_rounds(
    run: FlowRun, rooms: RunRooms, parent: Path, data_key: str, configs: list[SelfTrainingConfig], rounds: int
) -> tuple[list[list[FineTune]], list[tuple[str, str]]]:
    """The rounds of :func:`mlc.training.rounds.self_training_rounds`, the driver the library's
    tuning runs too. Round 1 fine-tunes every configuration from ``parent`` on the pseudo-labels of
    the run's tables; each later round re-labels every room with the last round's pick (into
    ``rounds/<k>/tables`` in the capture's folder of the work directory) and fine-tunes that.

    Returns the fine-tunes of each round that ran, and per round the checkpoint that predicted its
    pseudo-labels with the tables holding them.
    """
    logger = get_run_logger()
    sources = [(str(parent), run.tables)]

    def one_round(number: int, start: FineTune | None) -> list[FineTune]:
        if start is None:
            return run.fine_tune(rooms, parent, configs, number, run.tables, data_key)
        checkpoint = Path(start.selected["checkpoint"])
        tables, sha = str(run.capture / "rounds" / str(number) / "tables"), file_sha256(checkpoint)
        if not run.relabel(checkpoint, sha, tables, rooms.scales):
            logger.error(
                "round %d: some rooms could not be re-labelled; the rounds stop at round %d", number, number - 1
            )
            return []
        sources.append((str(checkpoint), tables))
        return run.fine_tune(rooms, checkpoint, configs, number, tables, keys.round_key(data_key, number, sha))

    def report(number: int, pick: FineTune, go_on: bool) -> None:
        logger.info(
            "round %d: selection score %.4f (epoch %d, lr %g)%s",
            number,
            pick.selection_score,
            pick.selected_epoch,
            pick.lr,
            "" if go_on or number == rounds else "; no better model: the rounds stop",
        )

    return self_training_rounds(rounds, one_round, report), sources


def local_checkpoint(checkpoint: str | None, uri: str, work: Path) -> Path:
    """A checkpoint file for ``--checkpoint``: a path, None (shipped) or ``models:/`` (downloaded into the work
    directory)."""
    if checkpoint is not None and checkpoint.startswith("models:/"):
        return tracking.download_model(uri, checkpoint, work / "models" / digest(checkpoint)[:16])
    return resolve_checkpoint(checkpoint).resolve()


def run_adapt(task_runner: str = "thread", dask_address: str | None = None, **parameters: Any) -> dict:
    """Run the flow with per-room tasks on threads, or on a Dask cluster (``dask_address``; a local one if None)."""
    if task_runner == "dask":
        from prefect_dask import DaskTaskRunner

        runner = DaskTaskRunner(address=dask_address) if dask_address else DaskTaskRunner()
    else:
        check_choice("task runner", task_runner, TASK_RUNNERS)
        runner = ThreadPoolTaskRunner(max_workers=4)
    return adapt.with_options(task_runner=runner)(**parameters)
