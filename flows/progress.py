"""What a run of the flow ``adapt`` did, stage by stage: tasks and rooms computed, cached and
failed, and the failures with their reasons (the summary's ``stages``, ``failed_rooms`` and ``failed_tasks``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from prefect.futures import PrefectFuture, wait
from prefect.states import State

from flows.stages import STAGE, STAGES
from flows.tasking import RoomOutcome


@dataclass
class StageCounts:
    computed: int = 0
    cached: int = 0
    failed: int = 0

    def add(self, state: State) -> None:
        if state.is_failed() or state.is_crashed():
            self.failed += 1
        elif state.name == "Cached":
            self.cached += 1
        else:
            self.computed += 1


@dataclass
class Progress:
    """Task counts per stage and the failures (per room for the room stages, per task otherwise)."""

    stages: dict[str, StageCounts] = field(
        default_factory=lambda: {s.name: StageCounts() for s in STAGES if s.summary == "always"}
    )
    failures: list[dict] = field(default_factory=list)
    computed_rooms: dict[str, list[str]] = field(default_factory=dict)  # per room, the stages that computed it

    @property
    def failed_rooms(self) -> dict[str, str]:
        return {f["name"]: f"{f['stage']}: {f['reason']}" for f in self.failures if STAGE[f["stage"]].per_room}

    @property
    def failed_tasks(self) -> list[dict]:
        return [f for f in self.failures if not STAGE[f["stage"]].per_room]

    def settle(self, stage: str, futures: dict[str, PrefectFuture]) -> dict[str, Any]:
        """Wait for one stage of per-run tasks; count their states; return the results of those that succeeded."""
        wait(list(futures.values()))
        results = {}
        for name, future in futures.items():
            state = future.state
            if stage in self.stages:
                self.stages[stage].add(state)
            if state.is_completed():
                results[name] = future.result()
            else:
                self.failures.append(
                    {"stage": stage, "name": name, "reason": str(future.result(raise_on_failure=False))}
                )
        return results

    def settle_rooms(self, stage: str, outcomes: dict[str, RoomOutcome], failed: dict[str, str]) -> dict[str, Any]:
        """Count a per-room stage room by room (``failed``: the rooms of tasks that failed, with
        the failure); record the failures; return the results of the rooms that succeeded."""
        if (outcomes or failed) and STAGE[stage].summary == "when run" and stage not in self.stages:
            counts = self.stages | {stage: StageCounts()}
            self.stages = {s.name: counts[s.name] for s in STAGES if s.name in counts}  # in the pipeline's order
        reasons = failed | {room: outcome.error for room, outcome in outcomes.items() if outcome.error is not None}
        self.failures.extend({"stage": stage, "name": room, "reason": reason} for room, reason in reasons.items())
        succeeded = {room: outcome for room, outcome in outcomes.items() if outcome.error is None}
        for room, outcome in succeeded.items():
            if not outcome.reused:
                self.computed_rooms.setdefault(room, []).append(stage)
        if counts := self.stages.get(stage):
            counts.failed += len(reasons)
            counts.cached += sum(outcome.reused for outcome in succeeded.values())
            counts.computed += sum(not outcome.reused for outcome in succeeded.values())
        return {room: outcome.result for room, outcome in succeeded.items()}
