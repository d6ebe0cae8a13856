#!/usr/bin/env bash
# `make servers`: the two servers that workers on several machines share, on this machine,
# in the foreground until Ctrl-C (which stops both):
#   - PostgreSQL, holding the Optuna queue (database `somlab`) and the MLflow tracking store
#     (database `mlflow`), on HOST:PG_PORT with trust authentication for local connections;
#   - `mlflow server` on HOST:PORT over that store, serving the artifacts (checkpoints
#     included) from a folder of this machine (--serve-artifacts).
# Their data lasts: a second `make servers` starts them again on the same runs and queue.
# Where: $SOMLAB_SERVERS (default $SOMLAB_HOME/servers, else ./servers) holds the artifacts
# and MLflow's log; PostgreSQL's data and log are in $SOMLAB_PG_DATA, by default $SOMLAB_SERVERS/postgres,
# or as root (PostgreSQL then runs as the `postgres` user, who cannot enter /root)
# /var/lib/somlab/postgres.
# Prints the two variables workers need. Options via the environment: HOST (127.0.0.1),
# PORT (5000), PG_PORT (5433), MLFLOW_WORKERS (the server's uvicorn workers, 1: each busy
# starting worker takes a core; a busy machine answers uvicorn's health check late, so it
# waits UVICORN_TIMEOUT_WORKER_HEALTHCHECK, 120 s). To let other machines in, use HOST=0.0.0.0 and add their
# network to pg_hba.conf in the data folder: the server trusts whoever it lets connect.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=pg.sh
source tools/pg.sh

HOST="${HOST:-127.0.0.1}"
PORT="${PORT:-5000}"
PG_PORT="${PG_PORT:-5433}"
SERVERS="${SOMLAB_SERVERS:-${SOMLAB_HOME:-$PWD}/servers}"
MLFLOW="${MLFLOW:-.venv/bin/mlflow}"
MLFLOW_WORKERS="${MLFLOW_WORKERS:-1}"
export UVICORN_TIMEOUT_WORKER_HEALTHCHECK="${UVICORN_TIMEOUT_WORKER_HEALTHCHECK:-120}"
MLFLOW_PID=""

fail() {
    echo "servers.sh: $*" >&2
    exit 2
}

case "$PORT$PG_PORT$MLFLOW_WORKERS" in *[!0-9]*) fail "PORT, PG_PORT and MLFLOW_WORKERS must be numbers" ;; esac
[ -x "$MLFLOW" ] || fail "no $MLFLOW (run make install first)"
mkdir -p "$SERVERS" || fail "cannot create $SERVERS"
SERVERS="$(cd "$SERVERS" && pwd)"
pg_setup
PG_DATA="$SERVERS/postgres"
[ -n "$PG_USER" ] && PG_DATA="/var/lib/somlab/postgres"
PG_DATA="${SOMLAB_PG_DATA:-$PG_DATA}"
PG_LOG="$PG_DATA/server.log" # where the server's user can write it

stop() {
    trap - EXIT INT TERM
    if [ -n "$MLFLOW_PID" ]; then
        kill -TERM -- "-$MLFLOW_PID" 2>/dev/null || true  # the server and its workers
        for _ in $(seq 20); do
            kill -0 -- "-$MLFLOW_PID" 2>/dev/null || break
            sleep 1
        done
        kill -KILL -- "-$MLFLOW_PID" 2>/dev/null || true  # still starting after 20 s
        wait "$MLFLOW_PID" 2>/dev/null || true
    fi
    as_pg "$PG_BIN/pg_ctl" -D "$PG_DATA" -m fast -w -s stop 2>/dev/null || true
    echo "servers.sh: stopped; their data stays in $PG_DATA and $SERVERS" >&2
}

if [ ! -f "$PG_DATA/PG_VERSION" ]; then
    mkdir -p "$PG_DATA"
    [ -n "$PG_USER" ] && chown "$PG_USER" "$PG_DATA"
    chmod 700 "$PG_DATA"
    as_pg "$PG_BIN/initdb" -D "$PG_DATA" -U somlab --auth=trust -E UTF8 --no-locale \
        >"$SERVERS/initdb.log" || fail "initdb failed, see $SERVERS/initdb.log"
    printf '%s\n' "max_connections = 200" >>"$PG_DATA/postgresql.conf"
fi
if as_pg "$PG_BIN/pg_ctl" -D "$PG_DATA" status >/dev/null 2>&1; then
    fail "a PostgreSQL already runs on $PG_DATA (another make servers?); stop that one first"
fi
trap 'exit 130' INT TERM
as_pg "$PG_BIN/pg_ctl" -D "$PG_DATA" -l "$PG_LOG" -w -s \
    -o "-c listen_addresses=$HOST -c port=$PG_PORT -c unix_socket_directories=''" start ||
    fail "PostgreSQL did not start, see $PG_LOG"
trap stop EXIT # from here on, the servers are ours to stop
for db in somlab mlflow; do
    "$PG_BIN/psql" -h "$HOST" -p "$PG_PORT" -U somlab -d postgres -tAc \
        "select 1 from pg_database where datname = '$db'" | grep -q 1 ||
        "$PG_BIN/createdb" -h "$HOST" -p "$PG_PORT" -U somlab "$db"
done
DB="postgresql+psycopg://somlab@$HOST:$PG_PORT"

# a session of its own, so that stopping it stops its job runners too
setsid "$MLFLOW" server --backend-store-uri "$DB/mlflow" \
    --artifacts-destination "$SERVERS/mlartifacts" --serve-artifacts \
    --host "$HOST" --port "$PORT" --workers "$MLFLOW_WORKERS" >"$SERVERS/mlflow.log" 2>&1 &
MLFLOW_PID=$!
up=""
for _ in $(seq 120); do
    kill -0 "$MLFLOW_PID" 2>/dev/null || fail "mlflow server stopped, see $SERVERS/mlflow.log"
    if .venv/bin/python -c "import urllib.request as u; u.urlopen('http://$HOST:$PORT/health', timeout=2)" \
        2>/dev/null; then
        up=1
        break
    fi
    sleep 1
done
[ -n "$up" ] || fail "mlflow server did not answer in 120 s, see $SERVERS/mlflow.log"
cat <<MSG
servers.sh: PostgreSQL at $HOST:$PG_PORT (data $PG_DATA), MLflow tracking server at http://$HOST:$PORT (artifacts $SERVERS/mlartifacts, log $SERVERS/mlflow.log)
Workers (each with its own SOMLAB_HOME):
  export MLFLOW_TRACKING_URI=http://$HOST:$PORT
  export Q=$DB/somlab
  somlab reproduce --profile quick --storage \$Q --workers 0   # queue
  somlab worker --profile quick --storage \$Q                  # on each machine
Ctrl-C stops both servers.
MSG
wait "$MLFLOW_PID" || true
fail "mlflow server stopped, see $SERVERS/mlflow.log"
