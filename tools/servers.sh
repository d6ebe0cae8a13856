#!/usr/bin/env bash
# `make servers`: the two servers that workers on several machines share, on this machine,
# in the foreground until Ctrl-C (which stops both):
#   - PostgreSQL, holding the Optuna queue (database `somlab`) and the MLflow tracking store
#     (database `mlflow`), on HOST:PG_PORT. Both databases belong to the role `somlab`,
#     which is not a superuser and logs in with a password only (scram-sha-256). The
#     password is generated on the first start and kept in $SOMLAB_SERVERS/pgpass, a libpq
#     password file (mode 0600, readable by its owner only): workers read it through
#     PGPASSFILE (somlab's default: $SOMLAB_HOME/servers/pgpass) or take it in the URL.
#     The superuser is the server's own OS user, reachable only over a unix socket in the
#     data folder (mode 0700): nobody else can log in as it;
#   - `mlflow server` on HOST:PORT over that store, serving the artifacts (checkpoints
#     included) from a folder of this machine (--serve-artifacts). It authenticates nobody:
#     whoever reaches HOST:PORT can read, change and delete every run and artifact, so keep
#     it on 127.0.0.1 or a private network (README, "Many machines").
# Their data lasts: a second `make servers` starts them again on the same runs and queue.
# Where: $SOMLAB_SERVERS (default $SOMLAB_HOME/servers, else ./servers) holds the artifacts,
# MLflow's log and the password file; PostgreSQL's data and log are in $SOMLAB_PG_DATA, by
# default $SOMLAB_SERVERS/postgres, or as root (PostgreSQL then runs as the `postgres` user,
# who cannot enter /root) /var/lib/somlab/postgres.
# Prints the variables workers need. Options via the environment: HOST (127.0.0.1), PORT
# (5000), PG_PORT (5433), PG_ALLOW (networks besides this machine that may log in to
# PostgreSQL as `somlab` with the password, comma-separated CIDRs, e.g. 10.1.0.0/16; with
# HOST=0.0.0.0), MLFLOW_WORKERS (the server's uvicorn workers, 1: each busy starting
# worker takes a core; a busy machine answers uvicorn's health check late, so it waits
# UVICORN_TIMEOUT_WORKER_HEALTHCHECK, 120 s).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=pg.sh
source tools/pg.sh

HOST="${HOST:-127.0.0.1}"
PORT="${PORT:-5000}"
PG_PORT="${PG_PORT:-5433}"
PG_ALLOW="${PG_ALLOW:-}"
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
case "$PG_ALLOW" in *[!0-9a-fA-F.:/,]*) fail "PG_ALLOW must be comma-separated CIDRs (10.1.0.0/16), got '$PG_ALLOW'" ;; esac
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
        rm -f "$SERVERS/mlflow.pid"
    fi
    as_pg "$PG_BIN/pg_ctl" -D "$PG_DATA" -m fast -w -s stop 2>/dev/null || true
    echo "servers.sh: stopped; their data stays in $PG_DATA and $SERVERS" >&2
}

PASSFILE="$SERVERS/pgpass"
if [ ! -f "$PG_DATA/PG_VERSION" ]; then
    mkdir -p "$PG_DATA"
    [ -n "$PG_USER" ] && chown "$PG_USER" "$PG_DATA"
    chmod 700 "$PG_DATA"
    # the superuser is the server's OS user (initdb's default), by peer authentication
    # over the socket in the data folder; everyone else by password (pg_hba.conf below)
    as_pg "$PG_BIN/initdb" -D "$PG_DATA" --auth-local=peer --auth-host=scram-sha-256 -E UTF8 \
        --no-locale >"$SERVERS/initdb.log" || fail "initdb failed, see $SERVERS/initdb.log"
    printf '%s\n' "max_connections = 200" "password_encryption = scram-sha-256" \
        >>"$PG_DATA/postgresql.conf"
fi
if as_pg "$PG_BIN/pg_ctl" -D "$PG_DATA" status >/dev/null 2>&1; then
    fail "a PostgreSQL already runs on $PG_DATA (another make servers?); stop that one first"
fi
socket="$PG_DATA/.s.PGSQL.$PG_PORT"
[ "${#socket}" -lt 100 ] || fail "the data folder's path is too long for PostgreSQL's socket ($socket); set SOMLAB_PG_DATA to a shorter one"
if grep -Eq '^[^#]*[[:space:]]trust([[:space:]]|$)' "$PG_DATA/pg_hba.conf" 2>/dev/null; then
    fail "$PG_DATA trusts every local connection (made by an earlier make servers, with a superuser open to every local user); export its runs (somlab export), then move it away and start again"
fi
# who may log in, rewritten at each start: the server's OS user as superuser over the
# private socket; `somlab` to its two databases with the password, from this machine and
# from PG_ALLOW's networks
{
    echo "# written by tools/servers.sh at each start"
    echo "local all all peer"
    echo "host somlab,mlflow somlab 127.0.0.1/32 scram-sha-256"
    echo "host somlab,mlflow somlab ::1/128 scram-sha-256"
    IFS=, read -ra nets <<<"$PG_ALLOW"
    for net in "${nets[@]}"; do
        [ -n "$net" ] && echo "host somlab,mlflow somlab $net scram-sha-256"
    done
} >"$PG_DATA/pg_hba.conf.new"
[ -n "$PG_USER" ] && chown "$PG_USER" "$PG_DATA/pg_hba.conf.new"
mv "$PG_DATA/pg_hba.conf.new" "$PG_DATA/pg_hba.conf"
trap 'exit 130' INT TERM
as_pg "$PG_BIN/pg_ctl" -D "$PG_DATA" -l "$PG_LOG" -w -s \
    -o "-c listen_addresses=$HOST -c port=$PG_PORT -c unix_socket_directories='$PG_DATA' -c unix_socket_permissions=0700" start ||
    fail "PostgreSQL did not start, see $PG_LOG"
trap stop EXIT # from here on, the servers are ours to stop
admin() { as_pg "$PG_BIN/psql" -h "$PG_DATA" -p "$PG_PORT" -d postgres -v ON_ERROR_STOP=1 -qtA "$@"; }
if [ ! -s "$PASSFILE" ]; then
    # a new password, kept where only this user can read it (libpq's password file format)
    password="$(od -An -N24 -tx1 /dev/urandom | tr -d ' \n')"
    (
        umask 077
        printf '*:*:*:somlab:%s\n' "$password" >"$PASSFILE.new"
    )
    mv "$PASSFILE.new" "$PASSFILE"
fi
chmod 600 "$PASSFILE"
password="$(cut -d: -f5- "$PASSFILE" | head -n 1)"
case "$password" in "" | *[!0-9a-f]*) fail "$PASSFILE is not a password file of make servers; remove it to make a new password" ;; esac
# the role: no superuser, no new roles or databases; its password is the file's
admin -c "select 1 from pg_roles where rolname = 'somlab'" | grep -q 1 ||
    admin -c "create role somlab login" >/dev/null || fail "cannot create the role somlab, see $PG_LOG"
admin -c "alter role somlab nosuperuser nocreatedb nocreaterole noreplication nobypassrls login password '$password'" \
    >/dev/null || fail "cannot set the role somlab, see $PG_LOG"
for db in somlab mlflow; do
    admin -c "select 1 from pg_database where datname = '$db'" | grep -q 1 ||
        admin -c "create database $db owner somlab" >/dev/null || fail "cannot create database $db"
    admin -c "alter database $db owner to somlab" -c "revoke all on database $db from public" \
        -c "grant all on database $db to somlab" >/dev/null
done
unset password
export PGPASSFILE="$PASSFILE" # the tracking server's own connections
DB="postgresql+psycopg://somlab@$HOST:$PG_PORT"

# a session of its own, so that stopping it stops its job runners too
setsid "$MLFLOW" server --backend-store-uri "$DB/mlflow" \
    --artifacts-destination "$SERVERS/mlartifacts" --serve-artifacts \
    --host "$HOST" --port "$PORT" --workers "$MLFLOW_WORKERS" >"$SERVERS/mlflow.log" 2>&1 &
MLFLOW_PID=$!
echo "$MLFLOW_PID" >"$SERVERS/mlflow.pid" # its session, for whoever must stop it after a SIGKILL here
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
PostgreSQL's role somlab logs in with the password in $PASSFILE (mode 0600; copy it to a
worker's \$SOMLAB_HOME/servers/pgpass, or point PGPASSFILE at it).
Workers (each with its own SOMLAB_HOME):
  export MLFLOW_TRACKING_URI=http://$HOST:$PORT
  export PGPASSFILE=$PASSFILE
  export Q=$DB/somlab
  somlab reproduce --profile quick --storage \$Q --workers 0   # queue
  somlab worker --profile quick --storage \$Q                  # on each machine
Ctrl-C stops both servers.
MSG
wait "$MLFLOW_PID" || true
fail "mlflow server stopped, see $SERVERS/mlflow.log"
