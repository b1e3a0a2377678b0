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

deployments:
  - name: on-demand
    description: Adapt the layout model to the rooms of one data directory, when asked.
    entrypoint: flows/adapt.py:adapt
    work_pool:
      name: "{{ $MLC_WORK_POOL }}"
    parameters:
      workdir: "{{ $MLC_WORKDIR }}"

  - name: nightly
    description: >-
      Re-adapt every night over the capture directory. Cheap when nothing is new: every stage
      is cached on the content hash of what it reads, so only new rooms are computed.
    entrypoint: flows/adapt.py:adapt
    work_pool:
      name: "{{ $MLC_WORK_POOL }}"
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
    parameters:
      data_dir: "{{ $MLC_NIGHTLY_DATA_DIR }}"
      workdir: "{{ $MLC_WORKDIR }}"
