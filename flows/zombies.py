"""Flow runs whose process died (a killed worker, a lost machine) would stay Running forever, holding their
deployment's queue: a running flow sends a heartbeat event every ``PREFECT_FLOWS_HEARTBEAT_FREQUENCY`` seconds, and
the automation made here marks Crashed every flow run that went Running or sent a heartbeat and then sent neither
another heartbeat nor a final state within ``after_s`` seconds (Prefect's documented recipe for zombie runs, on the
open-source server, with Running added: a run killed before its first heartbeat, a watcher's look of a few seconds,
would escape the recipe). ``after_s`` must exceed the heartbeat's period.

``infra/stack.sh deploy`` runs ``python -m flows.zombies`` (the compose stack's deploy command does too); running
it again updates the automation.
"""

from __future__ import annotations

import os
from datetime import timedelta

from prefect.automations import Automation
from prefect.client.schemas.objects import StateType
from prefect.events.actions import ChangeFlowRunState
from prefect.events.schemas.automations import EventTrigger, Posture
from prefect.events.schemas.events import ResourceSpecification

NAME = "mlc: crash flow runs that stopped sending heartbeats"
HEARTBEAT = "prefect.flow-run.heartbeat"
RUNNING = "prefect.flow-run.Running"
FINAL_STATES = ("Completed", "Failed", "Cancelled", "Crashed")


def zombie_automation(after_s: float) -> Automation:
    """The automation: after Running or a heartbeat, expect a heartbeat or a final state within ``after_s`` seconds."""
    return Automation(
        name=NAME,
        description="A flow run that stopped sending heartbeats lost its process: mark it Crashed (flows/zombies.py).",
        trigger=EventTrigger(
            after={RUNNING, HEARTBEAT},
            expect={HEARTBEAT, *(f"prefect.flow-run.{state}" for state in FINAL_STATES)},
            match=ResourceSpecification({"prefect.resource.id": ["prefect.flow-run.*"]}),
            for_each={"prefect.resource.id"},
            posture=Posture.Proactive,
            threshold=1,
            within=timedelta(seconds=after_s),
        ),
        actions=[
            ChangeFlowRunState(state=StateType.CRASHED, message=f"no heartbeat for {after_s:g} s: its process died")
        ],
    )


def ensure_zombie_automation(after_s: float) -> Automation:
    """Create the automation on the Prefect server of ``PREFECT_API_URL``, or update it to ``after_s``."""
    wanted = zombie_automation(after_s)
    try:
        existing = Automation.read(name=NAME)
    except ValueError:  # Prefect's answer for a name it does not know
        return wanted.create()
    wanted.id = existing.id
    wanted.update()
    return wanted


if __name__ == "__main__":
    automation = ensure_zombie_automation(float(os.environ.get("MLC_ZOMBIE_AFTER_S", "120")))
    print(f"automation {automation.name!r}: {automation.trigger.within.total_seconds():g} s without a heartbeat")
