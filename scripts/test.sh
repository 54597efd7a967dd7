#!/usr/bin/env bash
# Set up (scripts/setup.sh), lint, and run the whole test suite on the CPU.
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh || exit 1
.venv/bin/ruff check . || exit 1
# 2 worker processes, each test file kept on one worker (its module fixtures and compiled programs
# are shared by its tests); EXUMI_TEST_WORKERS=0 runs in this process (e.g. for a debugger)
.venv/bin/python -m pytest -n "${EXUMI_TEST_WORKERS:-2}" --dist loadfile "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "error: pytest collected no tests" >&2
  exit 1
fi
exit "$rc"
