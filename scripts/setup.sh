#!/usr/bin/env bash
# One idempotent set-up: Debian packages, the Python venv, the Rust build.
# Seconds when everything is already in place.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/env.sh"
say() { printf '\033[1m[setup]\033[0m %s\n' "$*" >&2; }

# --- Debian packages ----------------------------------------------------------------------
# SAPIEN 3.0.3 renders on the CPU only with Mesa >= 25 lavapipe (bookworm-backports); the
# stock 22.3.6 lacks descriptorIndexing.
need_pkgs=()
# fonts-dejavu-core: the font `study` draws its figures with; slurm-wlm: the single-node
# cluster the study's Slurm recipe is tested on; chromium: the headless browser the web
# viewer (`view --web`) is tested in.
for p in libvulkan1 python3.11-venv python3.11-dev pkg-config libopenblas-dev fonts-dejavu-core slurm-wlm chromium; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || need_pkgs+=("$p")
done
mesa_ok() {
  local v; v="$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)"
  [ -n "$v" ] && dpkg --compare-versions "$v" ge 25
}
if [ ${#need_pkgs[@]} -gt 0 ] || ! mesa_ok; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    say "adding the bookworm-backports suite"
    echo "deb http://deb.debian.org/debian bookworm-backports main" | $SUDO tee /etc/apt/sources.list.d/slotscope-backports.list >/dev/null
  fi
  say "installing Debian packages: ${need_pkgs[*]} mesa-vulkan-drivers (backports)"
  $SUDO apt-get update -q
  [ ${#need_pkgs[@]} -gt 0 ] && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q "${need_pkgs[@]}"
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q -t bookworm-backports mesa-vulkan-drivers
fi

# --- Python venv --------------------------------------------------------------------------
if [ ! -x "$SLOTSCOPE_VENV/bin/python" ]; then
  say "creating the venv at $SLOTSCOPE_VENV (Debian's python3.11)"
  /usr/bin/python3.11 -m venv "$SLOTSCOPE_VENV"
fi
stamp="$SLOTSCOPE_VENV/.slotscope-stamp"
want="$(cat "$ROOT/sim_py/constraints.txt" "$ROOT/sim_py/pyproject.toml" | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null || true)" != "$want" ]; then
  say "installing Python packages (mani-skill 3.0.1, torch, numpy<2, rerun-sdk 0.36.3, ...)"
  "$SLOTSCOPE_VENV/bin/pip" install -q --upgrade pip
  "$SLOTSCOPE_VENV/bin/pip" install -q -r "$ROOT/sim_py/constraints.txt"
  "$SLOTSCOPE_VENV/bin/pip" install -q --no-deps "rerun-sdk==0.36.3"
  "$SLOTSCOPE_VENV/bin/pip" install -q --no-deps -e "$ROOT/sim_py"
  "$SLOTSCOPE_VENV/bin/rerun" analytics disable >/dev/null 2>&1 || true
  echo "$want" > "$stamp"
fi
# The editable install points at this checkout; re-point it if the clone moved.
if ! "$SLOTSCOPE_VENV/bin/python" -c "import slotscope_sim, sys; sys.exit(not slotscope_sim.__file__.startswith('$ROOT/'))" 2>/dev/null; then
  say "pointing the venv's slotscope_sim at $ROOT/sim_py"
  "$SLOTSCOPE_VENV/bin/pip" install -q --no-deps -e "$ROOT/sim_py"
fi

# --- Rust workspace -------------------------------------------------------------------------
say "building the workspace (profile dev, dependencies optimised) into $CARGO_TARGET_DIR"
(cd "$ROOT" && cargo build --workspace --bins --tests --quiet)

# pyo3 must load the libpython it was built against.
want_lib="$("$PYO3_PYTHON" -c 'import sysconfig; print(sysconfig.get_config_var("LIBDIR"))')/libpython3.11.so.1.0"
have_lib="$(ldd "$SLOTSCOPE_BIN" | awk '/libpython/ {print $3}')"
if [ "$(readlink -f "$have_lib")" != "$(readlink -f "$want_lib")" ]; then
  echo "setup: $SLOTSCOPE_BIN loads '$have_lib', expected '$want_lib' (check PYO3_PYTHON and LD_LIBRARY_PATH)" >&2
  exit 1
fi
say "ready: $SLOTSCOPE_BIN (libpython: $have_lib)"
