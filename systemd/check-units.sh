#!/usr/bin/env bash
# Check the unit files in this directory:
#   1. systemd-analyze verify for every *.service (binaries that are not installed on this
#      machine, e.g. /opt/gatewayd/.venv/bin/gatewayd, are replaced by temporary stubs in a
#      temporary copy of the unit; nothing is installed, everything is removed at exit);
#   2. systemd-analyze security --offline=yes for gatewayd.service: prints the exposure score
#      and fails if it is above $GATEWAYD_MAX_EXPOSURE (default 2.5); the scores of the helper
#      units are printed for information;
#   3. a light lint of 80-can0.network (networkd has no offline verifier).
# Environment: GATEWAYD_MAX_EXPOSURE (2.5), STRICT=1 (verify warnings fail), STRICT_BINARIES=0
# (1: a missing system binary such as /sbin/modprobe fails instead of being stubbed),
# VERBOSE=0 (1: print the full security tables).
# Exit 0: all good, or systemd-analyze is not available (skipped). Non-zero: a check failed.
set -euo pipefail

if ! command -v systemd-analyze >/dev/null 2>&1; then
    echo "check-units: SKIP: systemd-analyze not found"
    exit 0
fi

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
max="${GATEWAYD_MAX_EXPOSURE:-2.5}"
verbose="${VERBOSE:-0}"
echo "check-units: $(systemd-analyze --version | head -n1)"

tmp="$(mktemp -d "${TMPDIR:-/tmp}/gatewayd-units.XXXXXX")"
cleanup() { rm -rf -- "$tmp"; }
trap cleanup EXIT

mkdir -p "$tmp/units" "$tmp/stubs"
fail=0

# Copy each unit; replace every Exec*= binary that does not exist here by a stub.
for src in "$here"/*.service; do
    name="$(basename "$src")"
    dst="$tmp/units/$name"
    cp -- "$src" "$dst"
    # Exec lines: Key=[prefixes -@:+!]/path args...
    while IFS= read -r bin; do
        [ -n "$bin" ] || continue
        if [ ! -x "$bin" ]; then
            stub="$tmp/stubs/$(echo "$bin" | tr '/' '_')"
            printf '#!/bin/sh\nexit 0\n' >"$stub"
            chmod 0755 "$stub"
            # '#' as sed delimiter: paths contain no '#'.
            sed -i "s#\\([=@:+!-]\\)${bin}\\([[:space:]]\\|\$\\)#\\1${stub}\\2#g" "$dst"
            case "$bin" in
                /opt/gatewayd/*) echo "check-units: $name: $bin (installed at deploy time) -> stub" ;;
                *)
                    echo "check-units: WARN: $name: $bin not installed on this machine -> stub"
                    if [ "${STRICT_BINARIES:-0}" != 0 ]; then fail=1; fi
                    ;;
            esac
        fi
    done < <(sed -nE 's/^[[:space:]]*Exec[A-Za-z]+=[-@:+!]*(\/[^[:space:]]+).*/\1/p' "$src" | sort -u)
done

# 1. verify (all units in one call so that their mutual references resolve).
echo "check-units: systemd-analyze verify $(cd "$tmp/units" && echo *.service)"
# verify only warns about unknown keys or unparsable values ("..., ignoring"); with
# STRICT=1 (default) any message about our units counts as a failure.
vrc=0
vout="$(cd "$tmp/units" && systemd-analyze verify ./*.service 2>&1)" || vrc=$?
[ -z "$vout" ] || printf '%s\n' "$vout"
if [ "$vrc" != 0 ]; then
    echo "check-units: FAIL: systemd-analyze verify exited with $vrc"
    fail=1
elif [ "${STRICT:-1}" != 0 ] && printf '%s\n' "$vout" \
    | grep -E "$tmp/units/|^(\./)?[A-Za-z0-9_.@-]+\.service:" >/dev/null; then
    echo "check-units: FAIL: systemd-analyze verify reported problems in our units"
    fail=1
else
    echo "check-units: verify OK"
fi

# 2. security exposure scores.
score_of() { # unit file -> prints the score, or nothing
    local out
    out="$(systemd-analyze security --offline=yes "$1" 2>&1 || true)"
    if [ "$verbose" != 0 ]; then echo "$out"; fi
    printf '%s\n' "$out" | sed -nE 's/.*Overall exposure level for [^:]+: ([0-9]+(\.[0-9]+)?).*/\1/p' | tail -n1
}

for unit in "$tmp"/units/*.service; do
    name="$(basename "$unit")"
    score="$(score_of "$unit")"
    if [ -z "$score" ]; then
        echo "check-units: FAIL: no exposure score for $name"
        fail=1
        continue
    fi
    if [ "$name" = gatewayd.service ]; then
        if awk -v s="$score" -v m="$max" 'BEGIN { exit !(s <= m) }'; then
            echo "check-units: exposure $name: $score (<= $max) OK"
        else
            echo "check-units: FAIL: exposure $name: $score > $max"
            fail=1
        fi
    else
        echo "check-units: exposure $name: $score (informational)"
    fi
done

# 3. lint the networkd file.
net="$here/80-can0.network"
if [ -f "$net" ]; then
    if grep -qx 'Name=can0' "$net" && grep -qx '\[CAN\]' "$net" && grep -qE '^BitRate=' "$net" \
        && ! grep -vE '^[[:space:]]*(#.*)?$|^\[(Match|Link|Network|CAN)\]$|^[A-Za-z]+=.+$' "$net" >/dev/null; then
        echo "check-units: 80-can0.network lint OK"
    else
        echo "check-units: FAIL: 80-can0.network lint"
        fail=1
    fi
fi

if [ "$fail" != 0 ]; then
    echo "check-units: FAILED"
    exit 1
fi
echo "check-units: OK"
