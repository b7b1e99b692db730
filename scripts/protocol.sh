#!/usr/bin/env bash
# The procedural protocol in the paper's regime (README "Learning to match"): thousands of
# cross-spectral training pairs from one simulated rig (procedural seed 1, 2,000 scenes at 128x128),
# validation during training on unseen seed 1000 (50 scenes: it picks the best checkpoint), and the
# test on unseen seed 2000 (50 scenes), used only for the table. Rows: the two constants, StereoSGBM
# on the test pairs, Only SMN and the full method (ablate, same seed and budget), and the same-spectrum
# control (Only SMN trained and tested with the right view in VIS: what matching can reach when the
# spectra agree), and StereoSGBM on the full method's fake NIR of the left view against the real NIR
# (how well a same-spectrum matcher does on the translation), and on the left view's true NIR (what a
# perfect translator would give). The learned rows are scored again after occlusion filling by the
# left-right check of the SMN's two disparities (`--lr-fill 1`, E74), each beside its raw row.
# Usage: scripts/protocol.sh [OUT] [extra settings for every row, e.g. --set train.iterations=800]
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-checkpoints/protocol}"; shift || true
eval "$(scripts/libtorch.sh --env)"
cargo build --release --quiet
bin=target/release/xstereo
mkdir -p "$out"
common=(--config configs/cpu-small.toml --set data.procedural_count=2000 --set data.val=procedural
        --set data.val_seed=1000 --set data.val_count=50 --set train.val_every=100)
[[ -d "$out/test" ]] || "$bin" simulate procedural --count 50 --size 128x128 --seed 2000 --out "$out/test" >/dev/null
[[ -d "$out/test_vis" ]] || "$bin" simulate procedural --count 50 --size 128x128 --seed 2000 --right vis \
  --out "$out/test_vis" >/dev/null
"$bin" ablate "${common[@]}" "$@" --rows only_smn --rows stnf_smn_aux --eval-data "$out/test" \
  --out "$out/ablate" --quiet
ctrl="$out/same_spectrum"
if [[ -f "$ctrl/config.toml" ]]; then
  "$bin" train --resume "$ctrl" --quiet
else
  # The control keeps the plain photometric loss (no loss.nir_fit: its right view is not NIR).
  "$bin" train "${common[@]}" --overlay configs/ablations/only_smn.toml --set data.procedural_right=vis "$@" \
    --set loss.nir_fit=false --out "$ctrl" --quiet
fi
"$bin" eval --checkpoint "$ctrl/best" --data "$out/test_vis" --json "$out/same_spectrum.json" >/dev/null
for r in only_smn stnf_smn_aux; do
  "$bin" eval --checkpoint "$out/ablate/$r/best" --data "$out/test" --lr-fill 1 --json "$out/${r}_lr_fill.json" \
    >/dev/null
done
"$bin" eval --checkpoint "$ctrl/best" --data "$out/test_vis" --lr-fill 1 --json "$out/same_spectrum_lr_fill.json" \
  >/dev/null
source scripts/sgbm_venv.sh
# How well a same-spectrum matcher does on the translation: StereoSGBM on the full method's fake NIR of
# the left view against the real NIR right view (if the translator is good, this approaches SGBM on
# VIS/VIS; if not, it stays with SGBM on VIS/NIR).
fake="$out/fake_nir"
rm -rf "$fake"
"$bin" infer --folder "$out/test" --out-dir "$fake/raw" --checkpoint "$out/ablate/stnf_smn_aux/best" \
  --fake-nir fake_nir.png >/dev/null
for s in "$out"/test/*/; do
  n=$(basename "$s"); mkdir -p "$fake/pairs/$n"
  cp "$fake/raw/$n.fake_nir.png" "$fake/pairs/$n/left.png"; cp "$s/right.png" "$s/disp.pfm" "$fake/pairs/$n/"
done
# The ceiling of any translation: SGBM on the left view's true NIR (a perfect translator) against the
# right NIR.
true_nir="$out/true_nir"
rm -rf "$true_nir"
for s in "$out"/test/*/; do
  n=$(basename "$s"); mkdir -p "$true_nir/$n"
  cp "$s/left_nir.png" "$true_nir/$n/left.png"; cp "$s/right.png" "$s/disp.pfm" "$true_nir/$n/"
done
"$venv/bin/python" scripts/sgbm.py "$out/fake_nir/pairs" > "$out/sgbm_fake_nir.json"
"$venv/bin/python" scripts/sgbm.py "$true_nir" > "$out/sgbm_true_nir.json"
"$venv/bin/python" scripts/sgbm.py "$out/test" > "$out/sgbm_nir.json"
"$venv/bin/python" scripts/sgbm.py "$out/test_vis" > "$out/sgbm_vis.json"
python3 - "$out" <<'PY'
import csv, json, sys
out = sys.argv[1]
rows = list(csv.DictReader(open(f"{out}/ablate/ablation.csv")))
lines = ["| Method | right view | test EPE (px) | bad-2 (%) | bad-3 (%) | matching |", "|---|---|---|---|---|---|"]
for r in rows:
    lines.append(f"| {r['method']} | NIR | {float(r['mean EPE']):.2f} | {float(r['mean bad-2']):.1f} | "
                 f"{float(r['mean bad-3']):.1f} | {r['matching']} |")
oracle = next(float(r["mean EPE"]) for r in rows if r["row"] == "const_oracle")
def row(name, right, m):
    ok = "yes" if m["epe"] < oracle else "no"
    lines.append(f"| {name} | {right} | {m['epe']:.2f} | {m['bad2']:.1f} | {m['bad3']:.1f} | {ok} |")
row("StereoSGBM", "NIR", json.load(open(f"{out}/sgbm_nir.json"))["mean"])
row("StereoSGBM on the full method's fake NIR of the left view", "NIR", json.load(open(f"{out}/sgbm_fake_nir.json"))["mean"])
row("StereoSGBM on the left view's true NIR (a perfect translator)", "NIR", json.load(open(f"{out}/sgbm_true_nir.json"))["mean"])
row("StereoSGBM", "VIS (same spectrum)", json.load(open(f"{out}/sgbm_vis.json"))["mean"])
row("Only SMN, same-spectrum control", "VIS (same spectrum)", json.load(open(f"{out}/same_spectrum.json"))["mean"])
# Each learned row after occlusion filling by the left-right check (infer / eval --lr-fill 1).
for r in rows:
    if r["row"] in ("only_smn", "stnf_smn_aux"):
        row(f"{r['method']}, occlusion-filled (`--lr-fill 1`)", "NIR",
            json.load(open(f"{out}/{r['row']}_lr_fill.json"))["mean"])
row("Only SMN, same-spectrum control, occlusion-filled (`--lr-fill 1`)", "VIS (same spectrum)",
    json.load(open(f"{out}/same_spectrum_lr_fill.json"))["mean"])
# The full method's translation at its best checkpoint (validation scenes), beside the references.
best = json.load(open(f"{out}/ablate/stnf_smn_aux/best/val.json"))
refs = next(json.loads(l) for l in open(f"{out}/ablate/stnf_smn_aux/metrics.jsonl") if '"reference"' in l)
lines += ["", "| Left view given to the NIR supervision (validation scenes) | L1 to the true NIR | SSIM | "
          "sup_nir_ratio |", "|---|---|---|---|",
          f"| the full method's fake NIR (best checkpoint, step {best['step']}) | {best['trans_proc_l1']:.3f} | "
          f"{best['trans_proc_ssim']:.3f} | {best['sup_nir_ratio']:.3f} |",
          f"| grey VIS | {refs['trans_proc_l1_grey']:.3f} | {refs['trans_proc_ssim_grey']:.3f} | "
          f"{refs['sup_nir_ratio_grey']:.3f} |",
          f"| the true NIR (a perfect translator) | 0 | 1 | {refs['sup_nir_ratio_true']:.3f} |"]
open(f"{out}/protocol.md", "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
PY
echo "table: $out/protocol.md"
