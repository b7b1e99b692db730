#!/usr/bin/env bash
# The main job (README): obtains libtorch if needed, builds the release binary, trains the cpu-small
# preset on procedural cross-spectral scenes (the embedded default data; a rerun resumes or finds the
# run complete), then infers the disparity of a fresh procedural VIS/NIR pair and says where it went.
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
# A pair the network has not seen (another seed), 256x192, with exact ground truth.
"$bin" simulate procedural --count 1 --size 256x192 --seed 999 --out "$run/demo_pair" >/dev/null
pair="$run/demo_pair/proc_999_00000"
"$bin" infer "$pair/left.png" "$pair/right.png" -o "$run/demo_disp.pfm" --png "$run/demo_disp.png" --checkpoint "$run"
"$bin" eval --checkpoint "$run" --data "$run/demo_pair" --json "$run/demo_eval.json"
echo "run folder: $run (samples/, loss_curves.png, metrics.jsonl, checkpoints/)"
echo "disparity of $pair: $run/demo_disp.pfm and $run/demo_disp.png"
