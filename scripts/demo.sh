#!/usr/bin/env bash
# One command: set up, then run the main job on the embedded default
# (simulate a small forest, replay it through the pipeline, print the tree table).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/treeslam demo "$@"
