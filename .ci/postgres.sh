#!/usr/bin/env bash
# Runs a command beside a throwaway PostgreSQL server:  bash .ci/postgres.sh CMD [ARGS...]
#
# The server lives in a new temporary folder (data, log and its unix socket; no TCP port),
# trusts local connections, has one database `somlab`, and is exported to CMD as
# SOMLAB_TEST_POSTGRES_URL; SOMLAB_TEST_POSTGRES_CTL is its pg_ctl command line, for tests
# that stop and start it. It is stopped and its folder removed when this script exits,
# whatever CMD did; the script exits with CMD's status. PostgreSQL refuses to run as root:
# as root, the server runs as the `postgres` user (else `nobody`). Without PostgreSQL's server
# binaries, root installs Debian's `postgresql` package first.
set -euo pipefail

PG_DIR=""
# shellcheck source=../tools/pg.sh
source "$(dirname "$0")/../tools/pg.sh"

pg_start() {
    pg_setup
    local base="${TMPDIR:-/tmp}"
    [ -n "$PG_USER" ] && base=/tmp # every user can reach /tmp; root's TMPDIR may be private
    PG_DIR="$(mktemp -d "$base/somlab-pg.XXXXXX")"
    [ -n "$PG_USER" ] && chown "$PG_USER" "$PG_DIR"
    as_pg "$PG_BIN/initdb" -D "$PG_DIR/data" -U somlab --auth=trust -E UTF8 --no-locale \
        --no-sync >"$PG_DIR/initdb.log"
    # no TCP listener: the socket in PG_DIR is the only way in; durability is not needed.
    # In the config file, not on the command line: a test that restarts the server (with
    # SOMLAB_TEST_POSTGRES_CTL) starts it the same way.
    printf '%s\n' "listen_addresses = ''" "unix_socket_directories = '$PG_DIR'" \
        "fsync = off" "max_connections = 200" >>"$PG_DIR/data/postgresql.conf"
    as_pg "$PG_BIN/pg_ctl" -D "$PG_DIR/data" -l "$PG_DIR/server.log" -w -s start
    "$PG_BIN/createdb" -h "$PG_DIR" -U somlab somlab
    export SOMLAB_TEST_POSTGRES_URL="postgresql+psycopg://somlab@/somlab?host=$PG_DIR"
    # `$SOMLAB_TEST_POSTGRES_CTL stop -m immediate` (a crash) and `... start`
    local ctl="$PG_BIN/pg_ctl -D $PG_DIR/data -l $PG_DIR/server.log -w -s"
    [ -n "$PG_USER" ] && ctl="runuser -u $PG_USER -- $ctl"
    export SOMLAB_TEST_POSTGRES_CTL="$ctl"
    echo "postgres.sh: PostgreSQL ($("$PG_BIN/postgres" --version)) at $SOMLAB_TEST_POSTGRES_URL" >&2
}

pg_stop() {
    if [ -n "$PG_DIR" ] && [ -d "$PG_DIR/data" ]; then
        as_pg "$PG_BIN/pg_ctl" -D "$PG_DIR/data" -m immediate -w -s stop || true
    fi
    [ -n "$PG_DIR" ] && rm -rf "$PG_DIR"
    PG_DIR=""
}

if [ "$#" -eq 0 ]; then
    echo "usage: bash .ci/postgres.sh CMD [ARGS...]" >&2
    exit 2
fi
trap pg_stop EXIT
trap 'exit 130' INT TERM
pg_start
"$@"
