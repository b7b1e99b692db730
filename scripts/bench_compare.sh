#!/usr/bin/env bash
# xstereo against the lean PyTorch eager reference (scripts/pytorch_reference.py) on this machine: the
# same networks, sizes, batch, threads and precision, timed in the same run, one after the other.
# With no size given it runs the three sizes of issue 15: 128x128 batch 4 at the cpu-small widths,
# 256x192 batch 1 and 512x384 batch 1 at the paper's widths. PyTorch runs six times per size: in the
# paper's order with step 4 keeping step 3's translation graph (`keep`) and recomputing it
# (`recompute`), and in xstereo's order (`cut`: step 2's graph cut at each fake, step 4 before step 3's
# backward) with the GAN translations kept (`cut`), the NIR view's recomputed (`cut-fa`) or both
# (`cut-fab`), as `train.gan_translations` keep / recompute / recompute_both, and the last with step 4
# after step 3, its translations made again one view at a time (`cut-fab-r`, as
# `train.aux_translations = "recompute"`). xstereo runs six times too, once just before each
# reference run, so that both sides sample the same stretch of the host's drifting speed. The
# iteration, inference and peak ratios are the best of xstereo's six against the best of the
# reference's six for that figure (the strongest baseline), the step ratios the xstereo run just
# before the mode in xstereo's order and the translations that xstereo's JSON says it ran
# (`train.gan_translations` and `train.aux_translations`, `auto` resolved) against that mode (the
# orders move passes between steps, so step times of different orders do not compare).
# Prints the JSON lines, a Markdown table of ratios (xstereo / PyTorch; below 1 is faster or smaller),
# and each adjacent pair's iteration and inference ratios with their medians.
# Usage: scripts/bench_compare.sh [--precision fp32|bf16] [--threads N] [CONFIG WxH BATCH [ITERS] [WARMUP]]
set -euo pipefail
cd "$(dirname "$0")/.."
precision=fp32; threads=2
while [[ "${1:-}" == --* ]]; do
  case "$1" in
    --precision) precision="$2"; shift 2 ;;
    --threads) threads="$2"; shift 2 ;;
    *) echo "bench_compare: unknown option $1" >&2; exit 2 ;;
  esac
done
eval "$(scripts/libtorch.sh --env)"
cargo build --release --quiet
py="${XSTEREO_PYTHON:-$(dirname "$(dirname "$(dirname "$(dirname "$LIBTORCH")")")")/bin/python}"
[[ -x "$py" ]] || { echo "bench_compare: no Python beside libtorch at $py; set XSTEREO_PYTHON to a python with torch" >&2; exit 1; }
if [[ $# -ge 3 ]]; then
  runs=("$1 $2 $3 ${4:-5} ${5:-2}")
else
  runs=("configs/cpu-small.toml 128x128 4 15 3" "configs/paper.toml 256x192 1 3 1" "configs/paper.toml 512x384 1 2 1")
fi
echo "machine: $(lscpu | sed -n 's/^Model name: *//p' | head -1), $(nproc) cores; threads $threads; precision $precision"
lines=()
for r in "${runs[@]}"; do
  read -r cfg size batch iters warm <<< "$r"
  # The last field takes the rest of the line: the reference's flags for the config's model switches.
  read -r sw mw pool up flags < <("$py" - "$cfg" <<'PY'
import sys, tomllib
c = tomllib.load(open(sys.argv[1], "rb"))
m, l = c.get("model", {}), c.get("loss", {})
flags = [f for f, on in (("--grey-nir", m.get("grey_nir", False)), ("--colour-path", m.get("stn_colour_path", False))) if on]
flags += ["--supervision", l.get("supervision", "nir")]
if l.get("nir_fit", False):
    flags += ["--nir-fit", str(l.get("nir_fit_tile", 0))]
print(m.get("stn_width", 1.0), m.get("smn_width", 1.0), l.get("pool_size", 50), m.get("stn_upsample", "transpose"),
      " ".join(flags))
PY
)
  k=0
  for mode in keep recompute cut cut-fa cut-fab cut-fab-r; do
    case $mode in
      keep) order="--step4 keep" ;;
      recompute) order="--step4 recompute" ;;
      cut) order="--g-backward cut --step4 first" ;;
      cut-fa) order="--g-backward cut --step4 first --fake-a recompute" ;;
      cut-fab) order="--g-backward cut --step4 first --fake-a recompute --fake-b recompute" ;;
      cut-fab-r) order="--g-backward cut --step4 recompute --fake-a recompute --fake-b recompute" ;;
    esac
    # xstereo runs just before each of the reference's six: the host's speed drifts by tens of
    # percent over minutes, so each side gets six runs spread over the same stretch of time.
    rs=$(target/release/xstereo bench --config "$cfg" --size "$size" --set "train.batch=$batch" --set "train.precision=$precision" \
         --iters "$iters" --warmup "$warm" --threads "$threads" --device cpu 2>/dev/null)
    echo "xstereo (before $mode) $cfg $size batch $batch: $rs"
    # shellcheck disable=SC2086  # $flags and $order are empty or whole flags
    pt=$("$py" -W ignore scripts/pytorch_reference.py --width "$sw" --smn-width "$mw" --pool "$pool" --upsample "$up" $flags \
         --size "$size" --batch "$batch" --iters "$iters" --warmup "$warm" --threads "$threads" $order --precision "$precision")
    echo "pytorch ($mode) $cfg $size batch $batch: $pt"
    lines+=("$(basename "$cfg" .toml) $size b$batch	$k	$rs	$pt")
    k=$((k + 1))
  done
done
printf '%s\n' "${lines[@]}" | "$py" -c '
import json, sys
runs = {}
for line in sys.stdin:
    name, k, r, p = line.rstrip("\n").split("\t")
    runs.setdefault(name, []).append((int(k), json.loads(r), json.loads(p)))
# The reference mode in the xstereo order with the translations xstereo ran (its JSON names them,
# `auto` resolved): cut, cut-fa, cut-fab, or cut-fab-r where step 4 recomputes too.
def same_mode(r):
    k = {"keep": 2, "recompute": 3, "recompute_both": 4}[r["gan_translations"]]
    return 5 if k == 4 and r["aux_translations"] == "recompute" else k
cell = lambda x, y, unit: f"{x / y:.2f} ({x:.4g} / {y:.4g} {unit})"
print("| size | iteration | inference | peak RSS | step d | step g | step smn | step aux |")
print("|---|---|---|---|---|---|---|---|")
for name, rows in runs.items():
    xs, pt = [r for _, r, _ in rows], [p for _, _, p in rows]
    same = same_mode(xs[0])
    # The iteration, inference and peak: the best of the six xstereo runs against the best of the
    # six reference runs (one per mode). Each step: the xstereo run just before the reference mode
    # in the xstereo order against that mode (orders move passes between steps).
    best = lambda qs, f: min(q[f] for q in qs)
    row = [cell(best(xs, f), best(pt, f), u)
           for f, u in (("iteration_s", "s"), ("infer_s", "s"), ("peak_rss_mb", "MB"))]
    row += [cell(xs[same]["steps_s"][s], pt[same]["steps_s"][s], "s") for s in ("d", "g", "smn", "aux")]
    print(f"| {name} | " + " | ".join(row) + " |")
print()
print("Adjacent pairs (each xstereo run / the reference run just after it), iteration and inference, and their medians:")
modes = ("keep", "recompute", "cut", "cut-fa", "cut-fab", "cut-fab-r")
ratio = lambda r, p, f: r[f] / p[f]
IT, INF = "iteration_s", "infer_s"
mid = lambda v: 0.5 * (v[(len(v) - 1) // 2] + v[len(v) // 2])
for name, rows in runs.items():
    its = sorted(ratio(r, p, IT) for _, r, p in rows)
    infs = sorted(ratio(r, p, INF) for _, r, p in rows)
    pairs = [f"{modes[k]} {ratio(r, p, IT):.2f} / {ratio(r, p, INF):.2f}" for k, r, p in rows]
    print(f"- {name}: " + ", ".join(pairs) + f"; medians {mid(its):.2f} / {mid(infs):.2f}")
'
