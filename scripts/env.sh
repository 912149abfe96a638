# Shared settings for slotscope's scripts (sourced, not run).
# Both locations live outside the clone so repeated runs, CI's included, are incremental.
export SLOTSCOPE_VENV="${SLOTSCOPE_VENV:-$HOME/.cache/slotscope/venv}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/slotscope/target}"
# pyo3 builds against the venv's interpreter (Debian's python3.11); the binary's rpath then
# points at that interpreter's libpython.
export PYO3_PYTHON="$SLOTSCOPE_VENV/bin/python"
export SLOTSCOPE_BIN="${SLOTSCOPE_BIN:-$CARGO_TARGET_DIR/debug/slotscope}"
