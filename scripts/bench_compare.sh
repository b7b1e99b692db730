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
# `train.aux_translations = "recompute"`). The iteration, inference and peak ratios are taken
# against the best of the six for that figure (the strongest baseline), the step ratios against the
# mode in xstereo's order and the config's `train.gan_translations` and `train.aux_translations` (the
# orders move passes between steps, so step times of different orders do not compare).
# Prints the JSON lines, then a Markdown table of ratios (xstereo / PyTorch; below 1 is faster or smaller).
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
  read -r sw mw pool up fa aux flags < <("$py" - "$cfg" <<'PY'
import sys, tomllib
c = tomllib.load(open(sys.argv[1], "rb"))
m, l, t = c.get("model", {}), c.get("loss", {}), c.get("train", {})
flags = [f for f, on in (("--grey-nir", m.get("grey_nir", False)), ("--colour-path", m.get("stn_colour_path", False))) if on]
flags += ["--supervision", l.get("supervision", "nir")]
if l.get("nir_fit", False):
    flags += ["--nir-fit", str(l.get("nir_fit_tile", 0))]
print(m.get("stn_width", 1.0), m.get("smn_width", 1.0), l.get("pool_size", 50), m.get("stn_upsample", "transpose"),
      t.get("gan_translations", "recompute"), t.get("aux_translations", "keep"), " ".join(flags))
PY
)
  rs=$(target/release/xstereo bench --config "$cfg" --size "$size" --set "train.batch=$batch" --set "train.precision=$precision" \
       --iters "$iters" --warmup "$warm" --threads "$threads" --device cpu 2>/dev/null)
  echo "xstereo $cfg $size batch $batch: $rs"
  pts=()
  for mode in keep recompute cut cut-fa cut-fab cut-fab-r; do
    case $mode in
      keep) order="--step4 keep" ;;
      recompute) order="--step4 recompute" ;;
      cut) order="--g-backward cut --step4 first" ;;
      cut-fa) order="--g-backward cut --step4 first --fake-a recompute" ;;
      cut-fab) order="--g-backward cut --step4 first --fake-a recompute --fake-b recompute" ;;
      cut-fab-r) order="--g-backward cut --step4 recompute --fake-a recompute --fake-b recompute" ;;
    esac
    # shellcheck disable=SC2086  # $flags and $order are empty or whole flags
    pt=$("$py" -W ignore scripts/pytorch_reference.py --width "$sw" --smn-width "$mw" --pool "$pool" --upsample "$up" $flags \
         --size "$size" --batch "$batch" --iters "$iters" --warmup "$warm" --threads "$threads" $order --precision "$precision")
    echo "pytorch ($mode) $cfg $size batch $batch: $pt"
    pts+=("$pt")
  done
  same=${pts[2]}
  [[ $fa == recompute ]] && same=${pts[3]}
  [[ $fa == recompute_both ]] && same=${pts[4]}
  [[ $fa == recompute_both && $aux == recompute ]] && same=${pts[5]}
  lines+=("$(basename "$cfg" .toml) $size b$batch	$rs	$same$(printf '\t%s' "${pts[@]}")")
done
printf '%s\n' "${lines[@]}" | "$py" -c '
import json, sys
print("| size | iteration | inference | peak RSS | step d | step g | step smn | step aux |")
print("|---|---|---|---|---|---|---|---|")
for line in sys.stdin:
    name, r, same, *modes = line.rstrip("\n").split("\t")
    r, same, p = json.loads(r), json.loads(same), [json.loads(q) for q in modes]
    best = lambda f: min(f(q) for q in p)
    cell = lambda x, y, unit: f"{x / y:.2f} ({x:.4g} / {y:.4g} {unit})"
    row = [cell(r["iteration_s"], best(lambda q: q["iteration_s"]), "s"), cell(r["infer_s"], best(lambda q: q["infer_s"]), "s"),
           cell(r["peak_rss_mb"], best(lambda q: q["peak_rss_mb"]), "MB")]
    # Steps against the reference in the order xstereo uses (the other orders move passes between
    # steps, so their step times do not compare).
    row += [cell(r["steps_s"][s], same["steps_s"][s], "s") for s in ("d", "g", "smn", "aux")]
    print(f"| {name} | " + " | ".join(row) + " |")
'
