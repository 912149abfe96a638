#!/usr/bin/env bash
# The main job: set up, then run the bundled PickCube-v1 policy (assets/models) with the bundled
# spot-small encoder on 3 held-out seeds → recordings/demo.rrd (slot masks, binding, goal, labels).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
cd "$ROOT"
exec bash scripts/slotscope record --env PickCube-v1 --episodes 3 --seed 10000 --out recordings/demo.rrd "$@"
