#!/usr/bin/env bash
# A cross-spectral benchmark with real ground truth (README "Benchmark"). It renders the right views of
# the real RGB stereo scenes in ../shared/data/stereo_gt in NIR (xstereo simulate render), trains every
# ablation row on the cpu-small preset, evaluates them on held-out rendered scenes, and sets beside them
# the two constants (untrained, oracle), OpenCV's StereoSGBM on the same renderings and on the original
# RGB pairs, and the same-spectrum control (Only SMN trained and tested on the original RGB pairs).
#   train: rendered kitti2012_000070, eth3d_playground, mb2001_tsukuba + the 3 real VIS/NIR pairs
#          of cross_spectral/ + 64 procedural scenes (256x192)
#   test:  rendered mb2001_venus, mb2003_teddy, mb2003_cones, eth3d_terrace
# Usage: scripts/benchmark.sh [OUT] [--data-only] [extra xstereo ablate args, e.g. --set train.iterations=100]
#        --data-only makes the rendered training and test folders and stops (for scripts/finetune_real.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-checkpoints/benchmark}"; shift || true
data_only=0
if [[ "${1:-}" == --data-only ]]; then data_only=1; shift; fi
shared="${XSTEREO_SHARED_DATA:-../shared/data}"
[[ -d "$shared/stereo_gt" ]] || { echo "benchmark: $shared/stereo_gt is absent" >&2; exit 1; }
eval "$(scripts/libtorch.sh --env)"
cargo build --release --quiet
bin=target/release/xstereo
mkdir -p "$out"
"$bin" simulate render --input "$shared/stereo_gt" --out "$out/rendered" >/dev/null
rm -rf "$out/train" "$out/test" "$out/test_rgb"
mkdir -p "$out/train" "$out/test" "$out/test_rgb"
for s in kitti2012_000070 eth3d_playground mb2001_tsukuba; do cp -r "$out/rendered/$s" "$out/train/"; done
for s in "$shared"/cross_spectral/*/; do cp -r "$s" "$out/train/"; done
"$bin" simulate procedural --count 64 --size 256x192 --seed 77 --out "$out/train" >/dev/null
for s in mb2001_venus mb2003_teddy mb2003_cones eth3d_terrace; do
  cp -r "$out/rendered/$s" "$out/test/"
  cp -r "$shared/stereo_gt/$s" "$out/test_rgb/"
done
if ((data_only)); then echo "benchmark: data in $out/train and $out/test"; exit 0; fi
"$bin" ablate --config configs/cpu-small.toml --set data.format=folder --set "data.root=$out/train" \
  --eval-data "$out/test" --out "$out/ablate" --quiet "$@"
# The same-spectrum control: the RGB originals of the same training scenes (no VIS/NIR pairs), the
# procedural scenes with a VIS right view; the --set arguments of this call apply to it too.
sets=(); args=("$@")
for ((i = 0; i < ${#args[@]}; i++)); do [[ "${args[i]}" == --set ]] && sets+=(--set "${args[i + 1]}"); done
rm -rf "$out/train_rgb"; mkdir -p "$out/train_rgb"
for s in kitti2012_000070 eth3d_playground mb2001_tsukuba; do cp -r "$shared/stereo_gt/$s" "$out/train_rgb/"; done
"$bin" simulate procedural --count 64 --size 256x192 --seed 77 --right vis --out "$out/train_rgb" >/dev/null
# The control keeps the plain photometric loss (no loss.nir_fit: its right view is not NIR).
ctrl="$out/same_spectrum"
if [[ -f "$ctrl/config.toml" ]]; then "$bin" train --resume "$ctrl" --quiet; else
  "$bin" train --config configs/cpu-small.toml --overlay configs/ablations/only_smn.toml --set data.format=folder \
    --set "data.root=$out/train_rgb" "${sets[@]}" --set loss.nir_fit=false --out "$ctrl" --quiet
fi
"$bin" eval --checkpoint "$ctrl/best" --data "$out/test_rgb" --json "$out/same_spectrum.json" >/dev/null
source scripts/sgbm_venv.sh
"$venv/bin/python" scripts/sgbm.py "$out/test" > "$out/sgbm_rendered.json"
"$venv/bin/python" scripts/sgbm.py "$out/test_rgb" > "$out/sgbm_rgb.json"
"$venv/bin/python" - "$out" <<'PY'
import json, sys, csv
out = sys.argv[1]
rows = list(csv.reader(open(f"{out}/ablate/ablation.csv")))
head, body = rows[0], rows[1:]
scenes = ["mb2001_venus", "mb2003_teddy", "mb2003_cones", "eth3d_terrace"]
col = {h: i for i, h in enumerate(head)}
lines = ["| Method | input | " + " | ".join(f"{s} RMSE / bad-2" for s in scenes) + " | mean RMSE | mean EPE | mean bad-2 | matching |",
         "|---|---|" + "---|" * (len(scenes) + 4)]
oracle = next(float(r[col["mean EPE"]]) for r in body if r[0] == "const_oracle")
def verdict(name, epe):
    return "-" if name.startswith("const_") else ("yes" if epe < oracle else "no")
for r in body:
    cells = [f"{float(r[col[s + ' RMSE']]):.2f} / {float(r[col[s + ' bad-2']]):.1f}" for s in scenes]
    epe = float(r[col["mean EPE"]])
    lines.append(f"| {r[1]} | VIS + rendered NIR | " + " | ".join(cells) + f" | {float(r[col['mean RMSE']]):.2f} | {epe:.2f} | {float(r[col['mean bad-2']]):.1f} | {verdict(r[0], epe)} |")
for name, f, inp in [("StereoSGBM", "sgbm_rendered.json", "VIS + rendered NIR"), ("StereoSGBM", "sgbm_rgb.json", "original RGB pair")]:
    j = json.load(open(f"{out}/{f}"))
    cells = [f"{j[s]['rmse']:.2f} / {j[s]['bad2']:.1f}" for s in scenes]
    lines.append(f"| {name} | {inp} | " + " | ".join(cells) + f" | {j['mean']['rmse']:.2f} | {j['mean']['epe']:.2f} | {j['mean']['bad2']:.1f} | {verdict(name, j['mean']['epe'])} |")
ctrl = json.load(open(f"{out}/same_spectrum.json"))
per = dict((n, m) for n, m in ctrl["scenes"])
cells = [f"{per[s]['rmse']:.2f} / {per[s]['bad2']:.1f}" for s in scenes]
m = ctrl["mean"]
lines.append("| Only SMN, same-spectrum control | original RGB pair | " + " | ".join(cells) + f" | {m['rmse']:.2f} | {m['epe']:.2f} | {m['bad2']:.1f} | {verdict('ctrl', m['epe'])} |")
open(f"{out}/benchmark.md", "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
PY
echo "table: $out/benchmark.md"
