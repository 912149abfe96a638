#!/usr/bin/env bash
# Regenerates docs/gui.png: the desktop app under Xvfb, one expert PickCube-v1 episode with
# SPOT (seeded weights in the official format, from tests/reference/encoders.py).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/env.sh"
cd "$ROOT"
WEIGHTS="${TMPDIR:-/tmp}/slotscope-screenshot-weights"
[ -f "$WEIGHTS/checkpoint.pt.tar" ] || "$SLOTSCOPE_VENV/bin/python" tests/reference/encoders.py --out "$WEIGHTS"
xvfb-run -a -s "-screen 0 1600x1000x24" "$SLOTSCOPE_BIN" gui --episodes 1 --max-steps 25 \
  --encoder spot --weights "$WEIGHTS/checkpoint.pt.tar" --screenshot docs/gui.png
