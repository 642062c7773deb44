#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite. pytest's exit code 5 (no tests
# collected) is turned into a failure: a run that tests nothing must not pass.
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh || exit 1
# as in the service (service/cli.py): tiny matrices, BLAS threads only add contention
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}" OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
.venv/bin/ruff check . || exit 1
# type-check the packages (tests and benchmarks are left to ruff)
.venv/bin/mypy solver service replay_tools || exit 1
.venv/bin/python -m pytest -q "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests: failing" >&2
  exit 1
fi
exit "$rc"
