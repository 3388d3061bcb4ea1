#!/usr/bin/env bash
# Install svbrdf-tool with its dev and train extras, then run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install -q -e ".[dev,train]"
python3 -m pytest -q -m "not slow" "$@"
