#!/usr/bin/env bash
# xstereo against PyTorch eager on this machine, same networks, sizes, batch and threads: one JSON line
# each, then the ratios (xstereo / PyTorch; below 1 is faster or smaller).
# Usage: scripts/bench_compare.sh CONFIG WxH BATCH [ITERS] [WARMUP] [THREADS]
set -euo pipefail
cd "$(dirname "$0")/.."
cfg="$1"; size="$2"; batch="$3"; iters="${4:-5}"; warm="${5:-2}"; threads="${6:-$(nproc)}"
eval "$(scripts/libtorch.sh --env)"
cargo build --release --quiet
py="${XSTEREO_PYTHON:-$(dirname "$(dirname "$(dirname "$(dirname "$LIBTORCH")")")")/bin/python}"
[[ -x "$py" ]] || { echo "bench_compare: no Python beside libtorch at $py; set XSTEREO_PYTHON to a python with torch" >&2; exit 1; }
read -r sw mw pool < <("$py" - "$cfg" <<'PY'
import sys, tomllib
c = tomllib.load(open(sys.argv[1], "rb"))
m, l = c.get("model", {}), c.get("loss", {})
print(m.get("stn_width", 1.0), m.get("smn_width", 1.0), l.get("pool_size", 50))
PY
)
echo "machine: $(lscpu | sed -n 's/^Model name: *//p' | head -1), $(nproc) cores; threads $threads; $cfg at $size, batch $batch, $iters timed after $warm"
rs=$(target/release/xstereo bench --config "$cfg" --size "$size" --set "train.batch=$batch" --iters "$iters" --warmup "$warm" --threads "$threads" --device cpu 2>/dev/null)
echo "xstereo: $rs"
pt=$("$py" -W ignore scripts/pytorch_reference.py --width "$sw" --smn-width "$mw" --pool "$pool" --size "$size" --batch "$batch" --iters "$iters" --warmup "$warm" --threads "$threads")
echo "pytorch: $pt"
"$py" - "$rs" "$pt" <<'PY'
import json, sys
r, p = json.loads(sys.argv[1]), json.loads(sys.argv[2])
print("ratio iteration %.3f, inference %.3f, peak memory %.3f" % (r["iteration_s"] / p["iteration_s"], r["infer_s"] / p["infer_s"], r["peak_rss_mb"] / p["peak_rss_mb"]))
print("ratio per step: " + ", ".join("%s %.3f" % (k, r["steps_s"][k] / p["steps_s"][k]) for k in ("d", "g", "smn", "aux")))
PY
