#!/usr/bin/env bash
# Set up (if needed) and run the main job: a synthetic performer replayed into the live
# service, which calibrates itself and streams poses. Falls back to the batch pipeline
# (synth -> fit -> solve) where the live demo command is not available.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
if .venv/bin/bonestream demo --help >/dev/null 2>&1; then
  exec .venv/bin/bonestream demo "$@"
fi
out=$(mktemp -d)
.venv/bin/bonestream synth human --out "$out/human.c3d"
.venv/bin/bonestream fit "$out/human.c3d" --out "$out/skeleton.json" --report "$out/report.json"
echo "outputs in $out"
