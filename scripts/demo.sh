#!/usr/bin/env bash
# The main job: set up, then the two bundled PickCube-v1 policies on the same 3 held-out seeds:
# the pixel policy (spot-small slots → recordings/demo.rrd: slot masks, binding, goal, labels)
# and the state-token control (the simulator's object poses → recordings/demo-state.rrd), so
# perception is held against control. Extra flags go to both `record` runs.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
cd "$ROOT"
S="bash scripts/slotscope"
echo "== the bundled pixel policy (spot-small slots, 2d-exact goal)" >&2
$S record --env PickCube-v1 --episodes 3 --seed 10000 --out recordings/demo.rrd "$@"
echo "== the bundled state-token policy (ground-truth object tokens: is it the encoder or the policy?)" >&2
$S record --env PickCube-v1 --policy assets/models/pickcube-state-policy/ckpt --episodes 3 --seed 10000 \
  --out recordings/demo-state.rrd "$@"
