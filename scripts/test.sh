#!/usr/bin/env bash
# Set up, then run the whole test suite, both tiers. pytest's "no tests ran" (exit 5) counts as a failure.
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh || exit 1
.venv/bin/python -m pytest --slow "$@"   # both tiers (pytest alone: the fast one)
rc=$?
if [ "$rc" -eq 5 ]; then
    echo "scripts/test.sh: pytest collected no tests; failing" >&2
    exit 1
fi
exit "$rc"
