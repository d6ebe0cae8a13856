# PostgreSQL helpers, sourced by .ci/postgres.sh (a throwaway server for the tests) and
# tools/servers.sh (`make servers`, a lasting one for people). Sets PG_BIN (the server's
# binaries) and PG_USER (whom the server runs as: PostgreSQL refuses to run as root, so as
# root the `postgres` user, else `nobody`; empty for anyone else).

PG_BIN=""
PG_USER=""

pg_bindir() {
    local found
    if found="$(command -v initdb)"; then
        dirname "$(readlink -f "$found")"  # the real folder, with createdb beside initdb
        return
    fi
    found="$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1)"
    [ -n "$found" ] && echo "$found"
}

pg_install() {
    if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
        echo "${0##*/}: no PostgreSQL server binaries (initdb) and cannot install them" >&2
        exit 1
    fi
    echo "${0##*/}: installing Debian's postgresql package" >&2
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null
}

# finds (or installs) the binaries and chooses the user the server runs as
pg_setup() {
    PG_BIN="$(pg_bindir || true)"
    if [ -z "$PG_BIN" ]; then
        pg_install
        PG_BIN="$(pg_bindir)"
    fi
    if [ "$(id -u)" = 0 ]; then
        PG_USER=nobody
        id postgres >/dev/null 2>&1 && PG_USER=postgres
    fi
}

as_pg() {
    if [ -n "$PG_USER" ]; then
        runuser -u "$PG_USER" -- "$@"
    else
        "$@"
    fi
}
