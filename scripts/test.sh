#!/usr/bin/env bash
# The whole test suite: set up, then the simulator package's pytest, then every Rust test.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
source "$ROOT/scripts/env.sh"
cd "$ROOT"
echo "== layers (ARCHITECTURE.md)" >&2
python3 scripts/check_layers.py --self-test
python3 scripts/check_layers.py
echo "== pytest sim_py" >&2
"$SLOTSCOPE_VENV/bin/python" -m pytest -q sim_py/tests
echo "== cargo test" >&2
cargo test --workspace "$@"
