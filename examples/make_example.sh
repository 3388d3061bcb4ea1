#!/usr/bin/env bash
# Regenerate the bundled example scan (examples/brushed/scan) from the shipped model's
# patterns. Deterministic (seed 0); re-run after re-exporting models/default, then
# regenerate the goldens: python -m pytest tests/test_golden.py --regen-goldens
set -euo pipefail
cd "$(dirname "$0")/.."
svbrdf-tool simulate --material brushed --device builtin:lightstage-12288 \
    --patterns models/default/patterns.npy --resolution 256 --camera-scale 0.25 \
    --holdout 1 --holdout-kind sparse --seed 0 -o examples/brushed/scan
