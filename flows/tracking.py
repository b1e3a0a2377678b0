"""MLflow for the pipeline (architecture section 9): runs per fine-tune, the `room-layout` registry, aliases.

Only ``MlflowClient`` is used, never the thread-local active run, so that tasks on any thread
or Dask worker log to the run whose id they are given.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
import tempfile
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from mlflow import MlflowClient
from mlflow.artifacts import download_artifacts, list_artifacts
from mlflow.entities import Param
from mlflow.entities.model_registry import ModelVersion
from mlflow.exceptions import MlflowException
from mlflow.protos.databricks_pb2 import RESOURCE_DOES_NOT_EXIST

from flows.serving import CHECKPOINT_FILE, save_layout_model
from mlc.models.checkpoints import file_sha256
from mlc.selection import champion_moves
from mlc.training.self_training import EpochScore

EXPERIMENT = "adapt"
MODEL_NAME = "room-layout"
CHAMPION, CANDIDATE = "champion", "candidate"
MODEL_ARTIFACT = "model"  # a version's MLflow model (flows.serving), under its run's artifacts
BARE_MODEL_FILE = "model.pth"  # what a version's model artifact was before it was an MLflow model: the checkpoint alone


def tracking_uri(workdir: Path) -> str:
    """``MLFLOW_TRACKING_URI`` when set, else the embedded SQLite store in the work directory."""
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{(Path(workdir) / 'mlflow.db').resolve()}"


def embedded_store(uri: str) -> Path | None:
    """The file of an embedded SQLite store; None for a tracking server."""
    return Path(uri.removeprefix("sqlite:///")) if uri.startswith("sqlite:///") else None


def is_unreachable(error: BaseException | None) -> bool:
    """Whether an MLflow error means the server did not answer (worth a retry), not a refusal."""
    if not isinstance(error, MlflowException):
        return False
    status = error.get_http_status_code()
    return status >= 500 or "API request to" in str(error)


def run_link(uri: str, experiment: str, run_id: str | None) -> str:
    """Where to see a run: its page on a tracking server, or the ``mlflow ui`` command for a local store (no server
    call)."""
    if run_id is None:
        return "(none)"
    if uri.startswith("http"):
        return f"[{run_id}]({uri.rstrip('/')}/#/experiments/{experiment}/runs/{run_id})"
    return f"`{run_id}` (`mlflow ui --backend-store-uri {uri}`)"


def client(uri: str) -> MlflowClient:
    return MlflowClient(tracking_uri=uri, registry_uri=uri)


@contextmanager
def registry_lock(workdir: Path) -> Iterator[None]:
    """Exclusive access to the registry for the processes that share ``workdir``.

    It serialises creating the embedded store (concurrent creators of one SQLite store race) and
    the champion's compare-and-set. Runs on other machines against one tracking server do not
    share it (MLflow has no atomic alias update); give them one work directory on a shared disk.
    """
    path = Path(workdir) / ".registry.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def experiment_id(uri: str, workdir: Path) -> str:
    """The ``adapt`` experiment, created on first use with its artifacts in the work directory
    (for the embedded store; a server keeps its own artifact root)."""
    with registry_lock(workdir):
        mlflow = client(uri)
        found = mlflow.get_experiment_by_name(EXPERIMENT)
        if found is not None:
            return found.experiment_id
        location = (Path(workdir) / "mlartifacts").resolve().as_uri() if uri.startswith("sqlite:") else None
        return mlflow.create_experiment(EXPERIMENT, artifact_location=location)


def open_run(uri: str, experiment: str, key: str, name: str, tags: dict[str, str], folder: str) -> str:
    """The run of the fine-tune with content key ``key`` whose checkpoints are in ``folder``: one interrupted
    there (killed, failed, or left RUNNING by a killed process) is reopened and continued, so a resumed fine-tune
    keeps one run; otherwise a new run. Runs of one work directory take turns (:mod:`flows.work_turns`), so an
    unfinished run of the folder is never one still training; a fine-tune of the same key in another work
    directory has its own folder and its own run."""
    mlflow = client(uri)
    unfinished = mlflow.search_runs(
        [experiment],
        filter_string=(
            f"tags.fine_tune_key = '{key}' and tags.run_folder = '{folder}' and attributes.status != 'FINISHED'"
        ),
        order_by=["attributes.start_time DESC"],
        max_results=1,
    )
    if unfinished:
        run_id = unfinished[0].info.run_id
        mlflow.update_run(run_id, status="RUNNING")
        return run_id
    return mlflow.create_run(
        experiment, tags={**tags, "fine_tune_key": key, "run_folder": folder, "mlflow.runName": name}
    ).info.run_id


def close_abandoned_runs(uri: str, experiment: str, workdir: Path) -> list[str]:
    """Mark KILLED the fine-tune runs of ``workdir`` left RUNNING by a process that died (a killed worker): called by a
    run that holds the work directory's turn, when no fine-tune of it can be running. A later fine-tune of the same
    key still reopens and continues its run (:func:`open_run`). Returns their ids."""
    mlflow = client(uri)
    abandoned = mlflow.search_runs(
        [experiment],
        filter_string=f"attributes.status = 'RUNNING' and tags.run_folder LIKE '{Path(workdir) / 'runs'}/%'",
    )
    for run in abandoned:
        mlflow.set_terminated(run.info.run_id, status="KILLED")
    return [run.info.run_id for run in abandoned]


def log_params(uri: str, run_id: str, params: Mapping[str, object]) -> None:
    """A run's parameters in one request (a resumed run logs the same values again, which MLflow accepts)."""
    client(uri).log_batch(run_id, params=[Param(name, str(value)) for name, value in params.items()])


class EpochLog:
    """The ``on_epoch`` callback of a fine-tune logged to the MLflow run ``run_id``: each epoch's
    loss, checkpoint, selection score and H_MLC once (an epoch already in the run's history,
    logged before an interruption, is skipped), then ``report(entry)``."""

    def __init__(self, uri: str, run_id: str, report: Callable[[EpochScore], None]) -> None:
        self.mlflow = client(uri)
        self.run_id = run_id
        self.report = report
        self.logged = {metric.step for metric in self.mlflow.get_metric_history(run_id, "h_mlc")}

    def __call__(self, entry: EpochScore) -> None:
        if entry.epoch in self.logged:
            return
        if math.isfinite(entry.loss):
            self.mlflow.log_metric(self.run_id, "loss", entry.loss, step=entry.epoch)
        self.mlflow.log_artifact(self.run_id, str(entry.checkpoint), "checkpoints")
        self.mlflow.log_metric(self.run_id, "selection_score", entry.selection_score, step=entry.epoch)
        self.mlflow.log_metric(
            self.run_id, "h_mlc", entry.h_mlc, step=entry.epoch
        )  # last: it marks the epoch as logged
        self.logged.add(entry.epoch)
        self.report(entry)


@contextmanager
def finished_run(uri: str, run_id: str) -> Iterator[None]:
    """The run ends FINISHED when the block completes and FAILED when it raises; the block's error
    is the one raised, even when the tracking server is what failed."""
    try:
        yield
    except BaseException:
        with contextlib.suppress(Exception):
            client(uri).set_terminated(run_id, "FAILED")
        raise
    client(uri).set_terminated(run_id)


def log_ground_truth(uri: str, run_id: str, by_epoch: dict[int, dict[str, float]]) -> None:
    """Per-epoch GT metrics of a run (``gt_iou_2d`` ...), once: a re-run that scored from cache logs nothing again."""
    mlflow = client(uri)
    if not by_epoch or mlflow.get_metric_history(run_id, f"gt_{next(iter(next(iter(by_epoch.values()))))}"):
        return
    for epoch, metrics in sorted(by_epoch.items()):
        for name, value in metrics.items():
            mlflow.log_metric(run_id, f"gt_{name}", value, step=epoch)


@dataclass(frozen=True)
class Registration:
    registered_version: str
    champion_version: str
    champion_moved: bool
    previous_champion_score: float | None


def register_winner(
    uri: str,
    run_id: str,
    checkpoint: Path,
    tags: dict[str, str],
    selection: str,
    selection_score: float,
    champion_score: float | None,
    name: str = MODEL_NAME,
) -> Registration:
    """Register ``checkpoint`` (the winner of ``run_id``) as a version of ``name``; move the aliases.

    The same checkpoint bytes are registered once: a re-run that picks them again gets the
    existing version, tagged with its ``selection`` score's name and value. ``candidate`` points
    to the newest version; ``champion`` moves only when ``selection_score`` is lower than
    ``champion_score``, the current champion's score by the same selection score on the same
    rooms (None: there is no champion yet).
    """
    mlflow = client(uri)
    try:
        mlflow.get_registered_model(name)
    except MlflowException:
        mlflow.create_registered_model(
            name, description="360-MLC adapted room-layout models (HorizonNet); champion = lowest selection score"
        )
    sha = file_sha256(checkpoint)
    existing = [
        v
        for v in mlflow.search_model_versions(f"name = '{name}' and tags.checkpoint_sha256 = '{sha}'")
        if "upgraded_to" not in v.tags
    ]
    if existing:
        version = str(existing[0].version)
    else:
        with tempfile.TemporaryDirectory() as staging:
            mlflow.log_artifacts(
                run_id, str(save_layout_model(Path(checkpoint), Path(staging) / MODEL_ARTIFACT)), MODEL_ARTIFACT
            )
        source = f"runs:/{run_id}/{MODEL_ARTIFACT}"
        version = mlflow.create_model_version(
            name,
            source,
            run_id=run_id,
            tags={
                **tags,
                "checkpoint_sha256": sha,
                "selection": selection,
                "selection_score": repr(float(selection_score)),
            },
        ).version
        version = str(version)
        mlflow.set_registered_model_alias(name, CANDIDATE, version)
    moved = champion_moves(selection_score, champion_score)
    if moved:
        mlflow.set_registered_model_alias(name, CHAMPION, version)
    champion = str(mlflow.get_model_version_by_alias(name, CHAMPION).version)
    return Registration(
        registered_version=str(version),
        champion_version=str(champion),
        champion_moved=moved,
        previous_champion_score=champion_score,
    )


def champion_version(uri: str, name: str = MODEL_NAME) -> str | None:
    """The version the ``champion`` alias points to, or None."""
    try:
        return str(client(uri).get_model_version_by_alias(name, CHAMPION).version)
    except MlflowException:
        return None


def model_version(uri: str, model_uri: str) -> ModelVersion:
    """The registered version a ``models:/name@alias`` or ``models:/name/version`` URI names."""
    if not model_uri.startswith("models:/"):
        raise ValueError(f"not a registry URI: {model_uri}")
    store = embedded_store(uri)
    if store is not None and not store.is_file():  # opening it would create an empty store
        raise MlflowException(
            f"{model_uri}: no model is registered in this work directory yet ({store} does not exist;"
            " mlc adapt registers one)",
            error_code=RESOURCE_DOES_NOT_EXIST,
        )
    reference = model_uri.removeprefix("models:/")
    if "@" in reference:
        name, alias = reference.split("@", 1)
        return client(uri).get_model_version_by_alias(name, alias)
    name, _, version = reference.partition("/")
    if not version:
        raise ValueError(f"{model_uri}: name a version (models:/name/3) or an alias (models:/name@champion)")
    return client(uri).get_model_version(name, version)


def download_model(uri: str, model_uri: str, destination: Path) -> Path:
    """Fetch the checkpoint of a registered version (``models:/name@alias`` or ``models:/name/version``)
    into ``destination``: the weights of its MLflow model. A version registered before 2026-12-18 holds the bare
    checkpoint file instead, and is refused with the command that registers it again (``mlc upgrade-registry``)."""
    version = model_version(uri, model_uri)
    folder = Path(download_artifacts(artifact_uri=version.source, dst_path=str(destination), tracking_uri=uri))
    if (folder / "artifacts" / CHECKPOINT_FILE).is_file():
        return folder / "artifacts" / CHECKPOINT_FILE
    if (folder / BARE_MODEL_FILE).is_file():
        raise FileNotFoundError(
            f"{model_uri} is a bare checkpoint file, as versions were registered before 2026-12-18:"
            " `mlc upgrade-registry` registers it again as an MLflow model, its aliases with it"
        )
    raise FileNotFoundError(f"{model_uri} holds no layout model; it was not registered by this pipeline")


UPGRADED_ARTIFACT = "mlflow-model"  # where an upgraded version's MLflow model goes in its run


def upgrade_bare_versions(uri: str, workdir: Path, name: str = MODEL_NAME) -> dict[str, str]:
    """Register every version of ``name`` that is a bare checkpoint file (registered before
    2026-12-18) again as an MLflow model: same run and tags (``rooms_key`` under its present name ``data_key``),
    ``upgraded_from`` added; the aliases
    that named it move to the new version. Returns ``{old version: new version}``; a second call
    finds nothing to do."""
    mlflow = client(uri)
    upgraded: dict[str, str] = {}
    with registry_lock(Path(workdir)):
        try:
            aliases = mlflow.get_registered_model(name).aliases
        except MlflowException:  # no such registered model: nothing to upgrade
            return upgraded
        for version in sorted(mlflow.search_model_versions(f"name = '{name}'"), key=lambda v: int(v.version)):
            if "upgraded_to" in version.tags or is_mlflow_model(uri, version):
                continue
            with tempfile.TemporaryDirectory() as staging:
                folder = download_artifacts(artifact_uri=version.source, dst_path=staging, tracking_uri=uri)
                checkpoint = Path(folder) / BARE_MODEL_FILE
                mlflow.log_artifacts(
                    version.run_id,
                    str(save_layout_model(checkpoint, Path(staging) / UPGRADED_ARTIFACT)),
                    UPGRADED_ARTIFACT,
                )
            # Versions registered before 2026-12 named the rooms' content rooms_key.
            tags = {"data_key": version.tags.get("rooms_key"), **version.tags, "upgraded_from": str(version.version)}
            tags = {key: value for key, value in tags.items() if value is not None and key != "rooms_key"}
            new = str(
                mlflow.create_model_version(
                    name, f"runs:/{version.run_id}/{UPGRADED_ARTIFACT}", run_id=version.run_id, tags=tags
                ).version
            )
            mlflow.set_model_version_tag(name, str(version.version), "upgraded_to", new)
            for alias, target in aliases.items():
                if str(target) == str(version.version):
                    mlflow.set_registered_model_alias(name, alias, new)
            upgraded[str(version.version)] = new
    return upgraded


def is_mlflow_model(uri: str, version: ModelVersion) -> bool:
    """Whether a registered version is an MLflow model (its artifact has an MLmodel file), not a bare checkpoint."""
    return any(
        Path(entry.path).name == "MLmodel" for entry in list_artifacts(artifact_uri=version.source, tracking_uri=uri)
    )
