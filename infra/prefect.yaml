# Deployments of the flow `adapt` (flows/adapt.py). Deploy from the repository root:
#   infra/stack.sh deploy          (or: prefect --no-prompt deploy --all --prefect-file infra/prefect.yaml)
# {{ $VAR }} values are read from the environment at deploy time; infra/stack.sh sets them.
name: mlc360
prefect-version: 3.9.8

build: null
push: null

# The process worker runs flows from the repository checkout.
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $MLC_REPO }}"

# Runs of one deployment queue (the later ones wait, AwaitingConcurrencySlot in the UI); runs of any
# deployments over one work directory also take turns in the flow itself (flows/work_turns.py).
definitions:
  one_at_a_time: &one_at_a_time
    limit: 1
    collision_strategy: ENQUEUE

deployments:
  - name: on-demand
    description: Adapt the layout model to the rooms of one data directory, when asked.
    entrypoint: flows/adapt.py:adapt
    work_pool:
      name: "{{ $MLC_WORK_POOL }}"
    concurrency_limit: *one_at_a_time
    parameters:
      workdir: "{{ $MLC_WORKDIR }}"

  - name: nightly
    description: >-
      Re-adapt every night over the capture directory. Cheap when nothing is new: every stage
      is cached on the content hash of what it reads, so only new rooms are computed.
    entrypoint: flows/adapt.py:adapt
    work_pool:
      name: "{{ $MLC_WORK_POOL }}"
    concurrency_limit: *one_at_a_time
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
    parameters:
      data_dir: "{{ $MLC_NIGHTLY_DATA_DIR }}"
      workdir: "{{ $MLC_WORKDIR }}"

  # New rooms in $MLC_WATCH_DATA_DIR adapt the model without anyone asking (docs/scheduling.md):
  # the watcher looks every 30 s and emits one mlc.room.arrived event
  # per room it has not seen; the first event of a burst schedules one adapt run
  # $MLC_ARRIVAL_QUIET later, and the events within that window make no other run.
  - name: captures
    description: Look for new rooms in the capture folder and announce each with an mlc.room.arrived event.
    entrypoint: flows/watch.py:watch
    work_pool:
      name: "{{ $MLC_WORK_POOL }}"
    schedules:
      - interval: 30  # seconds (a literal: prefect deploy checks schedules before it fills in variables)
    parameters:
      data_dir: "{{ $MLC_WATCH_DATA_DIR }}"
      workdir: "{{ $MLC_WORKDIR }}"

  - name: on-arrival
    description: >-
      Adapt over a capture folder when new rooms arrive in it (events of the watcher), once per
      burst. The run lists the whole folder: its stages are cached, so only the new rooms cost.
    entrypoint: flows/adapt.py:adapt
    work_pool:
      name: "{{ $MLC_WORK_POOL }}"
    concurrency_limit: *one_at_a_time
    parameters:
      workdir: "{{ $MLC_WORKDIR }}"
    triggers:
      - type: event
        enabled: true
        match:
          prefect.resource.id: "mlc.captures.*"
        expect:
          - "mlc.room.arrived"
        for_each:
          - "prefect.resource.id"
        posture: Reactive
        threshold: 1
        within: "{{ $MLC_ARRIVAL_QUIET }}"
        schedule_after: "{{ $MLC_ARRIVAL_QUIET }}"
        parameters:
          data_dir: "{{ event.resource['mlc.data_dir'] }}"
          split: "{{ event.resource['mlc.split'] }}"
          epochs:  # a number from the environment: parsed as JSON when the trigger fires
            __prefect_kind: json
            value: "{{ $MLC_ARRIVAL_EPOCHS }}"
