#!/usr/bin/env bash
# mrhil bootstrap. Creates .venv on first use (and reinstalls when pyproject.toml changes).
#
#   ./run.sh hil [ARGS...]     the main job: `mrhil hil ARGS` (closed-loop HIL run, MCAP + Rerun output)
#   ./run.sh test [PYTEST...]  the whole CI sequence: apt packages if missing (user-mode-linux, gcc, kmod,
#                              iproute2, python3-venv), ruff, host tests, vcan tests inside `mrhil vcan run`;
#                              JUnit XML in results/; extra arguments go to both pytest lanes
#   ./run.sh mrhil ARGS...     any mrhil command from the bootstrapped venv
#   ./run.sh setup             only create/update .venv
set -uo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$ROOT" || exit 1
VENV="$ROOT/.venv"
PY="$VENV/bin/python"
STAMP="$VENV/.mrhil-install-stamp"
PYTHON="${PYTHON:-python3}"
VCAN_TIMEOUT_S=1500
VCAN_MEMORY=2048M

die() { echo "run.sh: error: $*" >&2; exit 1; }

bootstrap() {
    if [ ! -x "$PY" ]; then
        command -v "$PYTHON" >/dev/null || die "$PYTHON not found; install Python 3.10+"
        "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))' \
            || die "$("$PYTHON" -V 2>&1) is too old: mrhil needs Python 3.10+"
        echo "run.sh: creating .venv with $("$PYTHON" -V 2>&1)"
        "$PYTHON" -m venv "$VENV" \
            || die "could not create .venv (on Debian/Ubuntu: sudo apt-get install python3-venv)"
    fi
    local want
    want="$(cat pyproject.toml | sha256sum | cut -d' ' -f1)"
    if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$want" ] || ! "$VENV/bin/mrhil" --version >/dev/null 2>&1; then
        echo "run.sh: installing mrhil into .venv (pip install -e '.[dev,analysis,fuzz]')"
        if ! "$PY" -m pip install --disable-pip-version-check -q -e ".[dev,analysis,fuzz]"; then
            echo "run.sh: warning: '.[dev,analysis,fuzz]' failed (atheris has no wheel here?); without fuzz" >&2
            "$PY" -m pip install --disable-pip-version-check -q -e ".[dev,analysis]" \
                || die "pip install -e '.[dev,analysis]' failed"
        fi
        echo "$want" > "$STAMP"
    fi
}

# system_deps: the Debian packages the test lanes need, installed with apt where missing (root or sudo).
system_deps() {
    local need=() SUDO=""
    [ -x /usr/bin/linux.uml ] || command -v linux >/dev/null || need+=(user-mode-linux)
    command -v gcc >/dev/null || need+=(gcc)                 # builds the UML ptrace xstate shim once
    command -v modprobe >/dev/null || need+=(kmod)           # the guest loads vcan with modprobe -d
    command -v ip >/dev/null || need+=(iproute2)             # the guest creates vcan0 with ip link
    command -v systemd-analyze >/dev/null || need+=(systemd) # verifies deploy/*.service (test_systemd_unit)
    python3 -c 'import ensurepip, venv' 2>/dev/null || need+=(python3-venv)

    if [ "${#need[@]}" -gt 0 ]; then
        if [ "$(id -u)" -ne 0 ]; then
            command -v sudo >/dev/null || { echo "run.sh: need root or sudo to install: ${need[*]}" >&2; exit 1; }
            SUDO="sudo"
        fi
        echo "run.sh: installing ${need[*]}"
        $SUDO apt-get update || return 1
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y --no-install-recommends "${need[@]}" || return 1
    fi
}

# lane_result NAME RC FILTERED: 0 = pass. pytest's exit 5 means "no tests collected": a failure,
# because each lane has tests; only when the caller passed a filter may it legitimately match none.
lane_result() {
    local name="$1" rc="$2" filtered="$3"
    if [ "$rc" -eq 5 ]; then
        if [ "$filtered" -eq 1 ]; then
            echo "run.sh: $name lane: no tests matched the given arguments (pytest exit 5); not a failure"
            return 0
        fi
        echo "run.sh: $name lane: pytest collected NO tests (exit 5); the lane must not pass vacuously"
        return 1
    fi
    [ "$rc" -eq 0 ]
}

# fuzz_step: a bounded atheris run of each fuzz target (fuzz/README.md), FUZZ_S seconds each (< 60 s in
# all). New inputs go to a scratch directory (the committed corpus is only read); a crash leaves its
# input in results/fuzz/ and fails the step.
FUZZ_TARGETS=(decoder mcap formats)
FUZZ_S=12
fuzz_step() {
    "$PY" -c 'import atheris' 2>/dev/null || { echo "run.sh: fuzz: atheris is not installed in .venv"; return 1; }
    local t rc=0 work
    work="$(mktemp -d)" || return 1
    rm -rf results/fuzz && mkdir -p results/fuzz
    for t in "${FUZZ_TARGETS[@]}"; do
        mkdir -p "$work/$t"
        if timeout $((FUZZ_S + 6)) "$PY" "fuzz/fuzz_$t.py" "$work/$t" "fuzz/corpus/$t" -max_total_time="$FUZZ_S" \
            -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 -artifact_prefix="results/fuzz/$t-" \
            >"results/fuzz/$t.log" 2>&1; then
            echo "fuzz $t: ok ($(grep -o 'Done [0-9]* runs in [0-9]* second' "results/fuzz/$t.log" | tail -1))"
        else
            echo "fuzz $t: FAILED (log: results/fuzz/$t.log)"
            grep -A20 -m1 -E 'Uncaught Python exception|ERROR: libFuzzer' "results/fuzz/$t.log"
            rc=1
        fi
    done
    rm -rf "$work"
    return "$rc"
}

cmd_test() {
    system_deps || die "could not install the system packages the test lanes need"
    bootstrap
    local filtered=0 failed=() rc
    [ "$#" -gt 0 ] && filtered=1
    mkdir -p results
    rm -f results/junit-host.xml results/junit-vcan.xml

    echo "== ruff check ."
    "$VENV/bin/ruff" check . || failed+=("ruff")

    echo "== fuzz: ${FUZZ_TARGETS[*]}, ${FUZZ_S} s each (atheris)"
    fuzz_step || failed+=("fuzz")

    # Every environment skip has a MRHIL_REQUIRE_* switch (tests/conftest.py): set here, a missing tool,
    # package or privilege fails its tests instead of skipping them, so CI runs 0 skipped tests.
    # A caller may opt out of one (e.g. MRHIL_REQUIRE_RT=0 ./run.sh test when not root).
    local avx512=0 host_env=()
    grep -qw avx512f /proc/cpuinfo 2>/dev/null && avx512=1   # else the shim's zmm test has no code path
    require_switch() { host_env+=("$1=$([ "${!1:-$2}" = 1 ] && echo 1)"); }   # "1" or "" (off)
    require_switch MRHIL_REQUIRE_UML 1       # mrhil vcan run's User-Mode Linux VM (tests/test_vcan_run.py)
    require_switch MRHIL_REQUIRE_GCC 1       # the UML ptrace shim is compiled with gcc
    require_switch MRHIL_REQUIRE_AVX512 "$avx512"
    require_switch MRHIL_REQUIRE_ANALYSIS 1      # the analysis extra (Dask sweeps)
    require_switch MRHIL_REQUIRE_NETNS 1     # unshare -n: a private network namespace (tests/netns.py)
    require_switch MRHIL_REQUIRE_RT 1        # SCHED_FIFO + mlockall permitted (CI runs as root)
    require_switch MRHIL_REQUIRE_SYSTEMD 1   # systemd-analyze verify of deploy/*.service
    echo "== host lane: pytest -m 'not vcan' (${host_env[*]})"
    env "${host_env[@]}" "$PY" -m pytest -m "not vcan" --junitxml=results/junit-host.xml "$@"
    rc=$?
    lane_result host "$rc" "$filtered" || failed+=("host(exit $rc)")

    echo "== vcan lane: pytest -m vcan inside mrhil vcan run (MRHIL_REQUIRE_VCAN=1)"
    MRHIL_REQUIRE_VCAN=1 "$VENV/bin/mrhil" vcan run --timeout "$VCAN_TIMEOUT_S" --memory "$VCAN_MEMORY" -- \
        "$PY" -m pytest -m vcan -p no:cacheprovider --color=no --junitxml=results/junit-vcan.xml "$@"
    rc=$?
    lane_result vcan "$rc" "$filtered" || failed+=("vcan(exit $rc)")

    totals
    if [ "${#failed[@]}" -gt 0 ]; then
        echo "run.sh: FAILED: ${failed[*]}  (JUnit XML in results/)"
        return 1
    fi
    echo "run.sh: all lanes passed (JUnit XML in results/)"
}

# totals: one closing line over both lanes' JUnit XML ("N passed, N failed, N skipped").
totals() {
    "$PY" - <<'PY'
import glob
import xml.etree.ElementTree as ET

run = failed = skipped = 0
for path in sorted(glob.glob("results/junit-*.xml")):
    for suite in ET.parse(path).getroot().iter("testsuite"):
        run += int(suite.get("tests", 0))
        failed += int(suite.get("failures", 0)) + int(suite.get("errors", 0))
        skipped += int(suite.get("skipped", 0))
print(f"total: {run - failed - skipped} passed, {failed} failed, {skipped} skipped")
PY
}

cmd_hil() {
    bootstrap
    if "$VENV/bin/mrhil" --help | grep -A1 -E '^ +hil ' | grep -q '(unavailable'; then
        echo "run.sh: note: \`mrhil hil\` is not available in this checkout yet:" >&2
    fi
    exec "$VENV/bin/mrhil" hil "$@"
}

case "${1:-}" in
    hil) shift; cmd_hil "$@" ;;
    test) shift; cmd_test "$@" ;;
    mrhil) shift; bootstrap; exec "$VENV/bin/mrhil" "$@" ;;
    setup) bootstrap ;;
    *) sed -n '2,8p' "$0" | sed 's/^# \{0,1\}//'; exit 2 ;;
esac
