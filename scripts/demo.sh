#!/usr/bin/env bash
# The main command: sets up .venv (runtime dependencies only) and runs the trocarpose demo.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/bootstrap.sh" runtime
# no cd: relative paths (--out, the default ./trocarpose_demo) are the caller's, as for any command
exec trocarpose demo "$@"
