#!/usr/bin/env bash
# Mutation testing of birffd_cl/core and birffd_cl/engine with cosmic-ray, sampled and
# time-boxed.
#
# cosmic-ray is a tool here, not a project dependency: install it in the venv by hand
# (`pip install cosmic-ray`), never in pyproject.toml or CI. Then, from the repository root:
#
#   . .venv/bin/activate
#   tools/mutation.sh [WORKDIR]            # WORKDIR: default ${TMPDIR:-/tmp}/birffd-mutation
#
# Environment (all optional):
#   REV     source revision whose core/ and engine/ are mutated (default HEAD)
#   TESTS   the test folder to run (default: the work tree's tests/)
#   SAMPLE  how many mutants (default 150), spread evenly over the files in FILES
#   FILES   comma-separated modules to sample (default: core solver, closed_form, grid,
#           chain and engine warpmap; see tools/mutation.py)
#   BUDGET  seconds for the mutants (default 1500; with init and the baseline ~30 min)
#   RETRY_FROM  a previous run's session.sqlite: instead of a new sample, re-run its
#           survivors (and whatever its budget left pending) against TESTS
#
# cosmic-ray edits the modules it mutates in place, so it never runs in the work tree
# (other people edit it at the same time): the script lays `git archive REV` (read-only),
# TESTS and tools/ in WORKDIR/src, points birffd_cl.kernels at that copy's kernels, and runs
# there with PYTHONPATH on it. One core, one mutant at a time (tools/cosmic-ray.toml: the
# test command, a subset that covers core/ and engine/ with -x, and the per-mutant timeout).
#
# Results: WORKDIR/summary.json (killed / survived / incompetent counts), WORKDIR/survivors.txt
# (each survivor's diff), WORKDIR/run.log; `cr-report WORKDIR/session.sqlite` for more.
# To measure what a change to the tests buys, run both on the same REV (same sample):
#   TESTS=/path/to/old/tests REV=abc123 tools/mutation.sh /tmp/mutation-before
#   REV=abc123 tools/mutation.sh /tmp/mutation-after
# and after writing tests against the survivors, only those again:
#   REV=abc123 RETRY_FROM=/tmp/mutation-after/session.sqlite tools/mutation.sh /tmp/mutation-retry
set -euo pipefail

# The whole script is one function, read by bash before it runs: editing this file
# during a (30-minute) run cannot change what the run does.
main() {

ROOT=$(cd "$(dirname "$0")/.." && pwd)
WORKDIR=${1:-${TMPDIR:-/tmp}/birffd-mutation}
REV=${REV:-HEAD}
TESTS=${TESTS:-$ROOT/tests}
SAMPLE=${SAMPLE:-150}
BUDGET=${BUDGET:-1500}
FILES=${FILES:-}

command -v cosmic-ray >/dev/null || { echo "cosmic-ray not found: pip install cosmic-ray" >&2; exit 2; }
if [ -e "$WORKDIR" ]; then
  [ -f "$WORKDIR/.birffd-mutation" ] || { echo "$WORKDIR exists and is not ours" >&2; exit 2; }
  rm -rf "$WORKDIR"
fi
mkdir -p "$WORKDIR/src"
WORKDIR=$(cd "$WORKDIR" && pwd)
touch "$WORKDIR/.birffd-mutation"
SRC=$WORKDIR/src

git -C "$ROOT" archive "$REV" | tar -x -C "$SRC"
rm -rf "$SRC/tests" "$SRC/tools"
cp -r "$TESTS" "$SRC/tests"
cp -r "$ROOT/tools" "$SRC/tools"
find "$SRC" -name __pycache__ -prune -exec rm -rf {} +
# The editable install maps birffd_cl.kernels to the work tree's kernels/: this link wins.
ln -s ../kernels "$SRC/birffd_cl/kernels"
echo "rev $(git -C "$ROOT" rev-parse "$REV"), tests from $TESTS" | tee "$WORKDIR/run.log"

cd "$SRC"
export PYTHONPATH=$SRC PYTHONDONTWRITEBYTECODE=1
python - <<PY
import birffd_cl, birffd_cl.kernels as k
assert birffd_cl.__file__.startswith("$SRC"), birffd_cl.__file__
assert list(k.__path__)[0].startswith("$SRC"), k.__path__
PY

SESSION=$WORKDIR/session.sqlite
CONFIG=$SRC/tools/cosmic-ray.toml
if [ -n "${RETRY_FROM:-}" ]; then
  cp "$RETRY_FROM" "$SESSION"
  python tools/mutation.py retry "$SESSION" | tee -a "$WORKDIR/run.log"
else
  cosmic-ray init "$CONFIG" "$SESSION"
fi
t0=$(date +%s)
cosmic-ray baseline "$CONFIG" || { echo "baseline failed: the tests fail unmutated" >&2; exit 1; }
echo "baseline: $(( $(date +%s) - t0 )) s" | tee -a "$WORKDIR/run.log"
if [ -z "${RETRY_FROM:-}" ]; then
  python tools/mutation.py sample "$SESSION" --n "$SAMPLE" ${FILES:+--files "$FILES"} \
    | tee -a "$WORKDIR/run.log"
fi
python tools/mutation.py run "$SESSION" "$CONFIG" --budget "$BUDGET" | tee -a "$WORKDIR/run.log"
python tools/mutation.py report "$SESSION" --out "$WORKDIR" | tee -a "$WORKDIR/run.log"
}

main "$@"
exit
