#!/usr/bin/env bash
# Regenerates docs/gui.png: the desktop app under Xvfb, one PickCube-v1 episode of the bundled
# policy with the bundled spot-small encoder (the defaults).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/env.sh"
cd "$ROOT"
# The bundled models (assets/models): the spot-small slots bound to the cube, goal and arm.
xvfb-run -a -s "-screen 0 1600x1000x24" "$SLOTSCOPE_BIN" gui --episodes 1 --max-steps 40 \
  --screenshot docs/gui.png
