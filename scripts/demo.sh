#!/usr/bin/env bash
# The main job (README): obtains libtorch if needed, builds the release binary, trains the cpu-small
# preset on procedural cross-spectral scenes (the embedded default data; validated on unseen scenes
# during training, the best checkpoint kept; a rerun resumes or finds the run complete), then evaluates
# the best checkpoint on 20 further unseen procedural VIS/NIR pairs against their exact ground truth,
# beside the oracle constant, and infers the disparity of one of them.
set -euo pipefail
cd "$(dirname "$0")/.."
eval "$(scripts/libtorch.sh --env)"
cargo build --release --quiet
bin=target/release/xstereo
run=checkpoints/default
if [[ -f "$run/config.toml" ]]; then
  "$bin" train --resume "$run" "$@"
else
  "$bin" train --config configs/cpu-small.toml --out "$run" "$@"
fi
# Pairs the network has not seen (another seed), at the network's size, with exact ground truth.
"$bin" simulate procedural --count 20 --size 128x128 --seed 999 --out "$run/demo_pairs" >/dev/null
pair="$run/demo_pairs/proc_999_00000"
"$bin" infer "$pair/left.png" "$pair/right.png" -o "$run/demo_disp.pfm" --png "$run/demo_disp.png" \
  --confidence "$run/demo_confidence.pfm" --checkpoint "$run/best"
"$bin" eval --checkpoint "$run/best" --data "$run/demo_pairs" --json "$run/demo_eval.json" | tail -4
python3 - "$run" <<'PY'
import json, sys
run = sys.argv[1]
best = json.load(open(f"{run}/best/val.json"))
refs = next(json.loads(l) for l in open(f"{run}/metrics.jsonl") if '"reference"' in l)
test = json.load(open(f"{run}/demo_eval.json"))["mean"]
print(f"best checkpoint: step {best['step']}, validation EPE {best['val_epe']:.2f} px, bad-3 {best['val_bad3']:.1f} %"
      f" (oracle constant {refs['const_oracle_epe']:.2f} px, {refs['const_oracle_bad3']:.1f} %)")
print(f"unseen demo pairs: EPE {test['epe']:.2f} px, bad-2 {test['bad2']:.1f} %, bad-3 {test['bad3']:.1f} %")
PY
echo "run folder: $run (samples/, loss_curves.png, metrics.jsonl, checkpoints/, best/)"
echo "disparity of $pair: $run/demo_disp.pfm and $run/demo_disp.png (confidence: $run/demo_confidence.png)"
