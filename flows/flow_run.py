"""One run of the flow ``adapt`` (:class:`FlowRun`): each method submits one stage's tasks and
waits for them (architecture section 7); the flow itself, its order and its summary are in
:mod:`flows.adapt`."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable

from flows import keys
from flows.progress import Progress
from flows.records import FineTune, RoomInputs, RunRooms, StageInputs
from flows.room_stages import IngestedRoom
from flows.stages import SCALE_STAGE, STAGE, STAGES
from flows.tasking import CONTENT, ROOMS_PER_TASK, run_room_stage
from mlc.footprints import LAYOUT_AGGREGATE
from mlc.models.checkpoints import file_sha256
from mlc.scenes.fingerprints import room_fingerprint
from mlc.scenes.mvl import first_listing, listed_elsewhere, owned_by
from mlc.training.self_training import SelfTrainingConfig


@dataclass
class FlowRun:
    """One run of the flow: what it reads and where it writes, its tasks (results and cache
    records in the work directory) and its progress. Each method submits one stage and waits
    for it, returning the results of what succeeded (rooms or fine-tunes)."""

    data: str
    split: str
    work: Path
    uri: str
    experiment: str
    aggregate: str
    rooms_per_task: int = ROOMS_PER_TASK
    upright: bool = True  # turn the panoramas upright (the align stage) before any stage reads them
    refine_heights: bool = False  # pseudo-labels and layouts lift the boundaries with re-estimated camera heights
    progress: Progress = field(default_factory=Progress)
    ingested: dict[str, IngestedRoom] = field(default_factory=dict)
    stamps: dict[str, str] = field(default_factory=dict)  # the rooms' stamps as the run read them (flows.watch)
    tasks: dict[str, Any] = field(init=False)

    def __post_init__(self) -> None:
        storage = dict(
            result_storage=self.work / "prefect" / "results",
            cache_policy=CONTENT.configure(key_storage=str(self.work / "prefect" / "cache")),
        )
        self.tasks = {
            stage.name: stage.task.with_options(**storage) if stage.cached else stage.task for stage in STAGES
        }

    @property
    def capture(self) -> Path:
        """The work directory's folder for this run's capture folder and split (:func:`flows.keys.capture_folder`)."""
        return keys.capture_folder(self.work, Path(self.data), self.split)

    @property
    def tables(self) -> str:
        return str(self.capture / "tables")

    @property
    def frames_dir(self) -> str:
        """Where the stages after ingest read the frames from: the capture's upright copy (in its folder of the work
        directory), or the capture folder itself when the run does not align."""
        return str(self.capture / "upright") if self.upright else self.data

    def room_stage(
        self, stage: str, tables: str, inputs: StageInputs, jobs: dict[str, tuple[RoomInputs, str]]
    ) -> dict[str, Any]:
        """Run a per-room stage (:func:`flows.tasking.run_room_stage`), count it room by room and
        return the results of the rooms that succeeded."""
        definition = STAGE[stage]
        outcomes, failed = run_room_stage(
            self.tasks[stage], definition.table, definition.code, tables, inputs, jobs, self.rooms_per_task
        )
        return self.progress.settle_rooms(stage, outcomes, failed)

    def ingest(self, scenes: dict[str, list], up_to_scale: bool) -> dict[str, IngestedRoom]:
        owner = first_listing(scenes)
        self.ingested = self.room_stage(
            "ingest",
            self.tables,
            StageInputs(self.data, self.split, declared_up_to_scale=up_to_scale),
            {
                room: (
                    RoomInputs(tuple(names), listed_by=owned_by(names, owner)),
                    keys.ingest_key(
                        self.split,
                        room,
                        up_to_scale,
                        listed_elsewhere(names, owner, room),
                        room_fingerprint(Path(self.data), names),
                    ),
                )
                for room, names in scenes.items()
            },
        )
        return self.ingested

    def align(self) -> dict[str, IngestedRoom]:
        """Turn the ingested rooms' panoramas upright into :attr:`frames_dir`; the rooms that were, each with the key of
        its upright images in the place of its images' key, so that every later key follows what the model reads."""
        aligned = self.room_stage(
            "align",
            self.tables,
            StageInputs(self.data, self.split, upright_dir=self.frames_dir),
            {
                room: (RoomInputs(ingested.frames), keys.align_key(ingested.files_key))
                for room, ingested in self.ingested.items()
            },
        )
        code = STAGE["align"].code
        self.ingested = {
            room: replace(self.ingested[room], images_key=keys.upright_images_key(self.ingested[room].images_key, code))
            for room in aligned
        }
        return self.ingested

    def infer(self, checkpoint: Path, checkpoint_sha: str, tables: str, rooms: Iterable[str]) -> dict[str, str]:
        return self.room_stage(
            "infer",
            tables,
            StageInputs(self.frames_dir, self.split, checkpoint=str(checkpoint), checkpoint_sha=checkpoint_sha),
            {
                room: (
                    RoomInputs(self.ingested[room].frames),
                    keys.infer_key(self.ingested[room].images_key, checkpoint_sha),
                )
                for room in rooms
            },
        )

    def scales(self, rooms: Iterable[str], checkpoint_sha: str) -> dict[str, float]:
        """Per room, 1 for metric poses, else the scale recovered from its boundaries (a room that cannot be scaled is
        set aside)."""
        rooms = list(rooms)
        recovered = self.room_stage(
            SCALE_STAGE,
            self.tables,
            StageInputs(self.frames_dir, self.split),
            {
                room: (
                    RoomInputs(self.ingested[room].frames),
                    keys.scale_key(
                        SCALE_STAGE, self.ingested[room].images_key, self.ingested[room].poses_key, checkpoint_sha
                    ),
                )
                for room in rooms
                if self.ingested[room].up_to_scale
            },
        )
        return {room: 1.0 for room in rooms if not self.ingested[room].up_to_scale} | recovered

    def pseudo_label(self, checkpoint_sha: str, tables: str, scales: dict[str, float]) -> dict[str, str]:
        return self.room_stage(
            "pseudo_labels",
            tables,
            StageInputs(self.frames_dir, self.split, aggregate=self.aggregate, refine_heights=self.refine_heights),
            {
                room: (
                    RoomInputs(self.ingested[room].frames, scale),
                    keys.pseudo_labels_key(
                        self.ingested[room].images_key,
                        self.ingested[room].poses_key,
                        scale,
                        checkpoint_sha,
                        self.aggregate,
                        self.refine_heights,
                    ),
                )
                for room, scale in scales.items()
            },
        )

    def relabel(self, checkpoint: Path, checkpoint_sha: str, tables: str, scales: dict[str, float]) -> bool:
        """Infer and pseudo-label every room again with ``checkpoint`` into ``tables``; whether all of them
        succeeded."""
        inferred = self.infer(checkpoint, checkpoint_sha, tables, scales)
        return set(self.pseudo_label(checkpoint_sha, tables, {room: scales[room] for room in inferred})) == set(scales)

    def fine_tune(
        self,
        rooms: RunRooms,
        checkpoint: Path,
        configs: list[SelfTrainingConfig],
        number: int,
        tables: str,
        round_key: str,
    ) -> list[FineTune]:
        """One fine-tune per configuration (they take turns) in round ``number``, from ``checkpoint``."""
        return list(
            self.progress.settle(
                "fine_tune",
                {
                    f"round={number} lr={config.lr:g}": (
                        self.tasks["fine_tune"].submit(
                            rooms,
                            str(checkpoint),
                            config,
                            number,
                            tables,
                            str(
                                self.work / "runs" / keys.run_folder(round_key, asdict(config), STAGE["fine_tune"].code)
                            ),
                            self.uri,
                            self.experiment,
                            content_key=keys.fine_tune_key(round_key, asdict(config), STAGE["fine_tune"].code),
                        )
                    )
                    for config in configs
                },
            ).values()
        )

    def score(
        self, rooms: dict[str, tuple[str, ...]], fine_tunes: list[FineTune], pseudo_label_sources: list[tuple[str, str]]
    ) -> None:
        checkpoints = keys.checkpoints_key(run.key for run in fine_tunes)
        self.room_stage(
            "score",
            self.tables,
            StageInputs(
                self.frames_dir,
                self.split,
                aggregate=self.aggregate,
                fine_tunes=tuple(fine_tunes),
                pseudo_labels=tuple(pseudo_label_sources),
            ),
            {
                room: (
                    RoomInputs(frames, has_gt=self.ingested[room].has_gt),
                    keys.score_key(self.ingested[room].files_key, checkpoints),
                )
                for room, frames in rooms.items()
            },
        )

    def register(
        self, rooms: RunRooms, winner: FineTune, parent: Path, parent_sha: str, data_key: str, model_name: str
    ) -> dict | None:
        """The registration's outcome; None when it failed (most likely the tracking server)."""
        arguments = (
            rooms,
            winner,
            str(parent),
            parent_sha,
            data_key,
            self.tables,
            self.uri,
            str(self.work),
            model_name,
        )
        return self.progress.settle("register", {"register": self.tasks["register"].submit(*arguments)}).get("register")

    def layouts(self, rooms: RunRooms, winner: FineTune, model: str, data_key: str) -> dict[str, str]:
        """The registered winner's layouts of every room (the ``layouts`` table; footprints from the
        consensus :data:`mlc.footprints.LAYOUT_AGGREGATE`, whatever the run's pseudo-labels used) and
        the floor plan of those that have one (``floor_plan`` in the capture's folder, with the rooms, data and
        model it covers); ``model`` names the version."""
        checkpoint = Path(winner.selected["checkpoint"])
        sha = file_sha256(checkpoint)
        layout_keys = {
            room: keys.layouts_key(
                self.ingested[room].images_key,
                self.ingested[room].poses_key,
                rooms.scales[room],
                sha,
                LAYOUT_AGGREGATE,
                self.refine_heights,
            )
            for room in rooms.frames
        }
        laid_out = self.room_stage(
            "layouts",
            self.tables,
            StageInputs(
                self.frames_dir,
                self.split,
                checkpoint=str(checkpoint),
                checkpoint_sha=sha,
                aggregate=LAYOUT_AGGREGATE,
                refine_heights=self.refine_heights,
                known_boundaries=winner.predictions,
            ),
            {
                room: (RoomInputs(frames, rooms.scales[room]), layout_keys[room])
                for room, frames in rooms.frames.items()
            },
        )
        title = f"{Path(self.data).name} ({self.split}): {len(laid_out)} rooms, {model}"
        coverage = {
            "data_dir": self.data,
            "split": self.split,
            "rooms": sorted(laid_out),
            "data_key": data_key,
            "model": model,
            "model_sha256": sha,
            "plan_key": keys.digest(*(layout_keys[room] for room in sorted(laid_out)), STAGE["floor_plan"].code),
        }
        future = self.tasks["floor_plan"].submit(
            self.tables, sorted(laid_out), str(self.capture / "floor_plan"), coverage, title
        )
        return self.progress.settle("floor_plan", {"floor_plan": future}).get("floor_plan", {})

    def pictures(self, rooms: RunRooms, winner: FineTune, fine_tunes: list[FineTune], data_key: str) -> list[str]:
        key = keys.pictures_key(
            data_key, keys.checkpoints_key(run.key for run in fine_tunes), winner.run_id, STAGE["pictures"].code
        )
        out_dir = str(self.work / "pictures" / winner.key[:16])
        future = self.tasks["pictures"].submit(
            rooms, winner, self.aggregate, self.tables, out_dir, self.uri, content_key=key
        )
        return self.progress.settle("pictures", {"pictures": future}).get("pictures", [])
