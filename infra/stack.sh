#!/usr/bin/env bash
# A local stack on 127.0.0.1: Prefect server, a process worker for the pool, an MLflow server.
#
#   infra/stack.sh start     start the three services (PIDs and logs under $MLC_STACK_DIR)
#   infra/stack.sh deploy    create the deployments adapt/on-demand, adapt/nightly, watch/captures and adapt/on-arrival
#   eval "$(infra/stack.sh env)"   point the prefect and mlflow commands of this shell at the stack
#   infra/stack.sh status    which services run
#   infra/stack.sh stop      stop them, by their recorded PIDs
#
# Settings (environment): PREFECT_PORT (4200), MLFLOW_PORT (5000), MLC_STACK_DIR (.mlc/stack),
# MLC_WORK_POOL (mlc-process), MLC_WORKDIR (work directory of deployed runs, $MLC_STACK_DIR/work),
# MLC_NIGHTLY_DATA_DIR (what the nightly deployment adapts on, .mlc/demo/data), MLC_FINE_TUNE_LIMIT
# (fine-tunes at once, 1); MLC_WATCH_DATA_DIR (the capture folder the watcher looks at, the nightly
# one; it looks every 30 s), MLC_ARRIVAL_QUIET (a burst's window, an ISO 8601 duration: PT60S),
# MLC_ARRIVAL_EPOCHS (the fine-tuning epochs of the runs it triggers, 10), MLC_ANNOUNCE_AGAIN_AFTER_S (when a
# room announced without a completed run is announced again, 3600); PREFECT_FLOWS_HEARTBEAT_FREQUENCY (30) and
# MLC_ZOMBIE_AFTER_S (120): a flow run without a heartbeat for that long is marked Crashed (flows/zombies.py).
#
# MLC_STACK_DB=postgres (default sqlite) puts both servers' stores on PostgreSQL, as in
# docker-compose.yml: a server from the Debian packages (apt-get install postgresql) started by this
# script on 127.0.0.1:$POSTGRES_PORT (5432) with its data in $MLC_STACK_DIR/postgres, owned by the
# postgres user when the script runs as root; databases prefect and mlflow, role $POSTGRES_USER (mlc)
# with $POSTGRES_PASSWORD (change-me); PG_BIN names the server's binaries (the newest installed).
#
# MLC_STACK_ARTIFACTS=s3 (default files, under $MLC_STACK_DIR/mlartifacts) puts MLflow's artifacts
# (checkpoints, pictures) in the bucket $S3_BUCKET (mlflow) of an S3 endpoint, as in
# docker-compose.yml: $MLFLOW_S3_ENDPOINT_URL with AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY when
# set (your MinIO or S3), else moto's S3 server (the dev extra) started by this script on
# 127.0.0.1:$S3_PORT (9000). moto keeps its objects in memory: they go when it stops.
set -euo pipefail

MLC_REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BIN="${MLC_BIN:-$MLC_REPO/.venv/bin}"
PREFECT_PORT="${PREFECT_PORT:-4200}"
MLFLOW_PORT="${MLFLOW_PORT:-5000}"
STACK="$(mkdir -p "${MLC_STACK_DIR:-$MLC_REPO/.mlc/stack}" && cd "${MLC_STACK_DIR:-$MLC_REPO/.mlc/stack}" && pwd)"
export MLC_REPO
export MLC_WORK_POOL="${MLC_WORK_POOL:-mlc-process}"
export MLC_WORKDIR="${MLC_WORKDIR:-$STACK/work}"
export MLC_NIGHTLY_DATA_DIR="${MLC_NIGHTLY_DATA_DIR:-$MLC_REPO/.mlc/demo/data}"
export MLC_WATCH_DATA_DIR="${MLC_WATCH_DATA_DIR:-$MLC_NIGHTLY_DATA_DIR}"
export MLC_ARRIVAL_QUIET="${MLC_ARRIVAL_QUIET:-PT60S}"
export MLC_ARRIVAL_EPOCHS="${MLC_ARRIVAL_EPOCHS:-10}"
export MLC_ANNOUNCE_AGAIN_AFTER_S="${MLC_ANNOUNCE_AGAIN_AFTER_S:-3600}"
# A flow run's heartbeat (seconds); a run silent for MLC_ZOMBIE_AFTER_S (its process died) is marked Crashed.
export PREFECT_FLOWS_HEARTBEAT_FREQUENCY="${PREFECT_FLOWS_HEARTBEAT_FREQUENCY:-30}"
export MLC_ZOMBIE_AFTER_S="${MLC_ZOMBIE_AFTER_S:-120}"
export PREFECT_HOME="$STACK/prefect-home"
export PREFECT_API_URL="http://127.0.0.1:$PREFECT_PORT/api"
export PREFECT_SERVER_ANALYTICS_ENABLED=false
export MLFLOW_TRACKING_URI="http://127.0.0.1:$MLFLOW_PORT"
MLC_STACK_DB="${MLC_STACK_DB:-sqlite}"
POSTGRES_PORT="${POSTGRES_PORT:-5432}"
POSTGRES_USER="${POSTGRES_USER:-mlc}"
POSTGRES_PASSWORD="${POSTGRES_PASSWORD:-change-me}"
MLC_STACK_ARTIFACTS="${MLC_STACK_ARTIFACTS:-files}"
S3_PORT="${S3_PORT:-9000}"
S3_BUCKET="${S3_BUCKET:-mlflow}"
mkdir -p "$STACK/pids" "$STACK/logs"

running() { [[ -f "$STACK/pids/$1.pid" ]] && kill -0 "$(cat "$STACK/pids/$1.pid")" 2>/dev/null; }

# Each service leads its own process group (setsid), so stopping it stops its children too.
launch() {
  local name=$1; shift
  if running "$name"; then echo "$name already running (pid $(cat "$STACK/pids/$name.pid"))"; return; fi
  setsid "$@" >"$STACK/logs/$name.log" 2>&1 < /dev/null &
  echo $! >"$STACK/pids/$name.pid"
  echo "started $name (pid $!, log $STACK/logs/$name.log)"
}

wait_for() {
  local name=$1 url=$2
  for _ in $(seq 1 120); do
    if "$BIN/python" -c "import sys, urllib.request; urllib.request.urlopen(sys.argv[1], timeout=2)" "$url" 2>/dev/null; then return; fi
    running "$name" || { echo "$name exited; see $STACK/logs/$name.log" >&2; tail -20 "$STACK/logs/$name.log" >&2; exit 1; }
    sleep 1
  done
  echo "$name did not answer at $url within 120 s" >&2; exit 1
}

# PostgreSQL refuses to run as root: as root, the server and its data belong to the postgres user.
AS_POSTGRES=()
[[ $(id -u) == 0 ]] && AS_POSTGRES=(runuser -u postgres --)

start_postgres() {
  local bin="${PG_BIN:-$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -1)}" data="$STACK/postgres"
  [[ -x "$bin/postgres" ]] || { echo "no PostgreSQL server found (PG_BIN=$bin); install it: apt-get install postgresql" >&2; exit 1; }
  if [[ ! -f "$data/PG_VERSION" ]]; then
    mkdir -p "$data"
    [[ $(id -u) == 0 ]] && chown postgres: "$data"
    "${AS_POSTGRES[@]}" test -w "$data" || { echo "the postgres user cannot write $data: every folder above MLC_STACK_DIR must be readable by it" >&2; exit 1; }
    (umask 077 && printf '%s\n' "$POSTGRES_PASSWORD" > "$STACK/pgpass.tmp")
    [[ $(id -u) == 0 ]] && chown postgres: "$STACK/pgpass.tmp"
    "${AS_POSTGRES[@]}" "$bin/initdb" -D "$data" -U "$POSTGRES_USER" --pwfile="$STACK/pgpass.tmp" --auth=scram-sha-256 >"$STACK/logs/initdb.log" 2>&1 \
      || { rm -f "$STACK/pgpass.tmp"; tail -20 "$STACK/logs/initdb.log" >&2; exit 1; }
    rm -f "$STACK/pgpass.tmp"
  fi
  # TCP on loopback only, no Unix socket (its default folder belongs to the system's own cluster).
  launch postgres "${AS_POSTGRES[@]}" "$bin/postgres" -D "$data" -p "$POSTGRES_PORT" -c listen_addresses=127.0.0.1 -c unix_socket_directories=
  for _ in $(seq 1 120); do "$bin/pg_isready" -q -h 127.0.0.1 -p "$POSTGRES_PORT" && break; running postgres || { tail -20 "$STACK/logs/postgres.log" >&2; exit 1; }; sleep 0.5; done
  "$bin/pg_isready" -q -h 127.0.0.1 -p "$POSTGRES_PORT" || { echo "postgres did not accept connections within 60 s; see $STACK/logs/postgres.log" >&2; exit 1; }
  export PGPASSWORD="$POSTGRES_PASSWORD"
  local psql=("$bin/psql" -h 127.0.0.1 -p "$POSTGRES_PORT" -U "$POSTGRES_USER" -d postgres -v ON_ERROR_STOP=1 -qtA)
  # The databases of docker-compose.yml: prefect (its POSTGRES_DB) and those of postgres-init.sql.
  [[ -n $("${psql[@]}" -c "SELECT 1 FROM pg_database WHERE datname = 'prefect'") ]] || "${psql[@]}" -c "CREATE DATABASE prefect"
  [[ -n $("${psql[@]}" -c "SELECT 1 FROM pg_database WHERE datname = 'mlflow'") ]] || "${psql[@]}" -f "$MLC_REPO/infra/postgres-init.sql"
}

# The S3 endpoint of MLflow's artifacts, with its bucket: the given one, else moto's server started here.
start_s3() {
  if [[ -z ${MLFLOW_S3_ENDPOINT_URL:-} ]]; then
    export MLFLOW_S3_ENDPOINT_URL="http://127.0.0.1:$S3_PORT" AWS_ACCESS_KEY_ID="${AWS_ACCESS_KEY_ID:-mlc}" AWS_SECRET_ACCESS_KEY="${AWS_SECRET_ACCESS_KEY:-change-me-too}" AWS_DEFAULT_REGION="${AWS_DEFAULT_REGION:-us-east-1}"
    launch s3 "$BIN/moto_server" -H 127.0.0.1 -p "$S3_PORT"
    wait_for s3 "$MLFLOW_S3_ENDPOINT_URL/moto-api/"
  fi
  "$BIN/python" - "$S3_BUCKET" <<'PY'
import os, sys
import boto3
s3 = boto3.client("s3", endpoint_url=os.environ["MLFLOW_S3_ENDPOINT_URL"], region_name=os.environ.get("AWS_DEFAULT_REGION", "us-east-1"))
if sys.argv[1] not in {bucket["Name"] for bucket in s3.list_buckets()["Buckets"]}:
    s3.create_bucket(Bucket=sys.argv[1])
PY
}

start() {
  local mlflow_store="sqlite:///$STACK/mlflow.db" artifacts="$STACK/mlartifacts"
  case "$MLC_STACK_DB" in
    sqlite) ;;
    postgres)
      start_postgres
      local server="$POSTGRES_USER:$POSTGRES_PASSWORD@127.0.0.1:$POSTGRES_PORT"
      mlflow_store="postgresql+psycopg://$server/mlflow"
      export PREFECT_API_DATABASE_CONNECTION_URL="postgresql+asyncpg://$server/prefect" ;;
    *) echo "MLC_STACK_DB must be sqlite or postgres, not $MLC_STACK_DB" >&2; exit 2 ;;
  esac
  case "$MLC_STACK_ARTIFACTS" in
    files) ;;
    s3) start_s3; artifacts="s3://$S3_BUCKET/" ;;
    *) echo "MLC_STACK_ARTIFACTS must be files or s3, not $MLC_STACK_ARTIFACTS" >&2; exit 2 ;;
  esac
  launch mlflow "$BIN/mlflow" server --host 127.0.0.1 --port "$MLFLOW_PORT" --workers 1 \
    --backend-store-uri "$mlflow_store" --artifacts-destination "$artifacts"
  launch prefect-server "$BIN/prefect" server start --host 127.0.0.1 --port "$PREFECT_PORT"
  wait_for prefect-server "$PREFECT_API_URL/health"
  "$BIN/prefect" work-pool inspect "$MLC_WORK_POOL" >/dev/null 2>&1 || "$BIN/prefect" work-pool create "$MLC_WORK_POOL" --type process >/dev/null
  # Fine-tunes queue one at a time on this machine (flows/adapt.py FINE_TUNE_LIMIT); raise it for more GPUs.
  "$BIN/prefect" gcl inspect mlc-fine-tune >/dev/null 2>&1 || "$BIN/prefect" gcl create mlc-fine-tune --limit "${MLC_FINE_TUNE_LIMIT:-1}" >/dev/null
  # Registrations one at a time, so that the champion's compare-and-set is atomic across workers.
  "$BIN/prefect" gcl inspect mlc-registry >/dev/null 2>&1 || "$BIN/prefect" gcl create mlc-registry --limit 1 >/dev/null
  launch prefect-worker "$BIN/prefect" worker start --pool "$MLC_WORK_POOL" --name "mlc-worker-$(hostname)"
  wait_for mlflow "$MLFLOW_TRACKING_URI/health"
  echo "Prefect UI: http://127.0.0.1:$PREFECT_PORT    MLflow UI: $MLFLOW_TRACKING_URI"
}

deploy() {
  cd "$MLC_REPO"
  "$BIN/prefect" --no-prompt deploy --all --prefect-file infra/prefect.yaml
  "$BIN/python" -m flows.zombies
}

# Stop the named services together: SIGTERM to each process group (SIGINT for PostgreSQL, its fast
# shutdown), up to 15 s for all of them to exit, then SIGKILL. (The Prefect worker takes all 15.)
halt() {
  local name pid names=() pids=()
  for name in "$@"; do
    [[ -f "$STACK/pids/$name.pid" ]] || continue
    pid="$(cat "$STACK/pids/$name.pid")"
    if kill -0 "$pid" 2>/dev/null; then
      if [[ $name == postgres ]]; then kill -INT -- "-$pid" 2>/dev/null || kill -INT "$pid"; else kill -TERM -- "-$pid" 2>/dev/null || kill -TERM "$pid"; fi
      names+=("$name") pids+=("$pid")
    else
      rm -f "$STACK/pids/$name.pid"
    fi
  done
  for _ in $(seq 1 30); do
    local alive=0
    for pid in "${pids[@]}"; do kill -0 "$pid" 2>/dev/null && alive=1; done
    (( alive )) || break
    sleep 0.5
  done
  for i in "${!pids[@]}"; do
    kill -0 "${pids[$i]}" 2>/dev/null && kill -KILL -- "-${pids[$i]}" 2>/dev/null
    rm -f "$STACK/pids/${names[$i]}.pid"
    echo "stopped ${names[$i]} (pid ${pids[$i]})"
  done
  return 0
}

stop() {
  halt prefect-worker prefect-server mlflow
  halt postgres s3  # last, once their clients are gone
}

status() {
  local services=(prefect-server prefect-worker mlflow)
  [[ $MLC_STACK_DB == postgres || -f "$STACK/pids/postgres.pid" ]] && services+=(postgres)
  [[ $MLC_STACK_ARTIFACTS == s3 || -f "$STACK/pids/s3.pid" ]] && services+=(s3)
  for name in "${services[@]}"; do
    if running "$name"; then echo "$name: running (pid $(cat "$STACK/pids/$name.pid"))"; else echo "$name: stopped"; fi
  done
}

case "${1:-}" in
  start) start ;;
  deploy) deploy ;;
  stop) stop ;;
  status) status ;;
  env) printf 'export PREFECT_API_URL=%s\nexport MLFLOW_TRACKING_URI=%s\nexport PREFECT_HOME=%s\n' "$PREFECT_API_URL" "$MLFLOW_TRACKING_URI" "$PREFECT_HOME" ;;
  *) echo "usage: $0 start|deploy|env|status|stop" >&2; exit 2 ;;
esac
