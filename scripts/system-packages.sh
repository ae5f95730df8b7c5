#!/usr/bin/env bash
# Installs the Debian packages the tests need, where they are missing.
#
#   scripts/system-packages.sh LOG PACKAGE=PROGRAM ...
#
# A package counts as present when PROGRAM (an absolute path) is executable. Missing ones are
# installed with apt-get: directly as root, through sudo otherwise (without a prompt when no
# terminal can answer one). apt's own output goes to LOG, not into the test output; on failure
# its last lines are shown. Where nothing can install them, one line says what to install.
set -euo pipefail
log=$1
shift
missing=()
for spec in "$@"; do
    package=${spec%%=*}
    program=${spec#*=}
    [ -x "$program" ] || missing+=("$package")
done
[ ${#missing[@]} -eq 0 ] && exit 0

want="the tests need ${missing[*]}"
if ! command -v apt-get >/dev/null 2>&1; then
    echo "$want: install ${missing[*]} with this system's package manager, then run make test again" >&2
    exit 1
fi
if [ "$(id -u)" -eq 0 ]; then
    as_root=()
elif command -v sudo >/dev/null 2>&1 && { [ -t 0 ] || sudo -n true 2>/dev/null; }; then
    as_root=(sudo)
else
    echo "$want: run 'sudo apt-get install ${missing[*]}' (or as root: apt-get install ${missing[*]}), then make test again" >&2
    exit 1
fi
mkdir -p "$(dirname "$log")"
echo "== apt-get install ${missing[*]} (its output: $log)"
if ! { "${as_root[@]}" apt-get update \
       && "${as_root[@]}" env DEBIAN_FRONTEND=noninteractive \
          apt-get install -y --no-install-recommends "${missing[@]}"; } >"$log" 2>&1; then
    tail -n 15 "$log" >&2
    echo "apt-get could not install ${missing[*]} (whole output: $log)" >&2
    exit 1
fi
