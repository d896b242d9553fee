#!/usr/bin/env bash
# One command: set up, then run the test suite (long evaluations are marked slow and left out).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
set +e
.venv/bin/python -m pytest "$@"
rc=$?
set -e
# pytest's exit 5 means no test was collected: that is a failure here, not a pass.
exit $rc
