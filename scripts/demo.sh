#!/usr/bin/env bash
# The main job: set up, then record 3 expert PickCube-v1 episodes to recordings/demo.rrd.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
cd "$ROOT"
exec bash scripts/slotscope record --env PickCube-v1 --policy expert --episodes 3 --seed 10000 --out recordings/demo.rrd "$@"
