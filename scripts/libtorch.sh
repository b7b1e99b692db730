#!/usr/bin/env bash
# Obtain libtorch 2.11.0 (the version tch 0.24.0 binds) from PyPI's torch wheel into a cache folder
# outside the checkout, keyed by version, and print the LIBTORCH path. Idempotent: a finished install
# is reused by later clones and CI runs. An already-set LIBTORCH is honoured and nothing is installed.
#
#   eval "$(scripts/libtorch.sh --env)"   # exports LIBTORCH for cargo
#   scripts/libtorch.sh                   # prints the path
set -euo pipefail
TORCH_VERSION=2.11.0
if [[ -n "${LIBTORCH:-}" ]]; then
  if [[ ! -f "$LIBTORCH/lib/libtorch_cpu.so" && ! -f "$LIBTORCH/lib/libtorch_cpu.dylib" ]]; then
    echo "libtorch.sh: LIBTORCH=$LIBTORCH is set but has no lib/libtorch_cpu.*" >&2
    exit 1
  fi
  dir="$LIBTORCH"
else
  cache="${XSTEREO_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/xstereo}"
  venv="$cache/torch-$TORCH_VERSION"
  done_mark="$venv/.xstereo-complete"
  if [[ ! -f "$done_mark" ]]; then
    echo "libtorch.sh: installing torch==$TORCH_VERSION from PyPI into $venv (once; about 4.6 GB)" >&2
    mkdir -p "$cache"
    # Serialise concurrent installs (two clones building at once).
    exec 9>"$cache/.torch-$TORCH_VERSION.lock"
    flock 9
    if [[ ! -f "$done_mark" ]]; then
      rm -rf "$venv"
      python3 -m venv "$venv"
      "$venv/bin/python" -m pip install --quiet --no-cache-dir "torch==$TORCH_VERSION" >&2
      touch "$done_mark"
    fi
  fi
  dir="$("$venv/bin/python" -W ignore -c 'import torch, os; print(os.path.dirname(torch.__file__))')"
fi
if [[ "${1:-}" == "--env" ]]; then
  printf 'export LIBTORCH=%q\n' "$dir"
else
  printf '%s\n' "$dir"
fi
