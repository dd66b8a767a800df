#!/usr/bin/env bash
# The test command: sets up .venv (with the training and test extras) and runs the suite.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/bootstrap.sh" dev
cd "$ROOT"
exec python -m pytest -n 2 "$@"
