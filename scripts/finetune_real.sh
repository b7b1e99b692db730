#!/usr/bin/env bash
# Models of the procedural protocol on the real benchmark scenes (README "Benchmark"), with and
# without fine-tuning on the test pairs themselves (`train --init`: the trained weights, fresh
# optimisers and schedule; no ground truth is read in training, as a user would adapt a model to a
# new rig's unlabeled pairs). For each of the protocol's Only SMN and full-method rows:
#   zero-shot   its best checkpoint (chosen on the procedural validation scenes) on the rendered test scenes
#   fine-tuned  that checkpoint trained further on the four unlabeled test pairs (left VIS, rendered right
#               NIR; their disp.pfm is not copied), the checkpoint chosen on the benchmark's real training
#               scenes (its rendered ones, with ground truth: kitti2012_000070, eth3d_playground,
#               mb2001_tsukuba), never on the test scenes
# Usage: scripts/finetune_real.sh PROTOCOL_OUT BENCH_OUT [extra settings of the fine-tuning, e.g.
#        --set train.iterations=200]; PROTOCOL_OUT from scripts/protocol.sh, BENCH_OUT from
#        scripts/benchmark.sh (its rendered test and training scenes).
#        FINETUNE_OUT=DIR writes the runs and the table there (default BENCH_OUT/finetune), so that
#        another fine-tuning budget can sit beside the first. FINETUNE_ROWS="stnf_smn_aux" fine-tunes
#        only the rows named (default: "only_smn stnf_smn_aux"). A PROTOCOL_OUT may be assembled from
#        other runs' row folders (PROTOCOL_OUT/ablate/ROW -> a run with best/); `scripts/benchmark.sh
#        BENCH_OUT --data-only` makes a BENCH_OUT without training its rows. The oracle constant is
#        scored here (`eval --constant oracle`), and each row's label says whether its config has the
#        per-image colour fit (loss.nir_fit).
set -euo pipefail
cd "$(dirname "$0")/.."
proto="${1:?usage: scripts/finetune_real.sh PROTOCOL_OUT BENCH_OUT [--set ...]}"
bench="${2:?usage: scripts/finetune_real.sh PROTOCOL_OUT BENCH_OUT [--set ...]}"
shift 2
rows="${FINETUNE_ROWS:-only_smn stnf_smn_aux}"
for f in $(for r in $rows; do echo "$proto/ablate/$r/best"; done) "$bench/test" "$bench/train" "$bench/rendered"; do
  [[ -e "$f" ]] || { echo "finetune_real: $f is absent (run scripts/protocol.sh and scripts/benchmark.sh first)" >&2; exit 1; }
done
eval "$(scripts/libtorch.sh --env)"
cargo build --release --quiet
bin=target/release/xstereo
source scripts/finetune.sh
out="${FINETUNE_OUT:-$bench/finetune}"
mkdir -p "$out"
# The unlabeled test pairs: images only.
rm -rf "$out/pairs" "$out/val"
for s in "$bench"/test/*/; do
  n=$(basename "$s"); mkdir -p "$out/pairs/$n"; cp "$s/left.png" "$s/right.png" "$out/pairs/$n/"
done
# Validation: the training scenes benchmark.sh took from its renderings (not the procedural ones).
mkdir -p "$out/val"
for s in "$bench"/train/*/; do
  n=$(basename "$s"); if [[ -d "$bench/rendered/$n" ]]; then cp -r "$s" "$out/val/"; fi
done
"$bin" eval --constant oracle --data "$bench/test" --json "$out/const_oracle.json" >/dev/null
for row in $rows; do
  ckpt="$proto/ablate/$row/best"
  "$bin" eval --checkpoint "$ckpt" --data "$bench/test" --json "$out/${row}_zero_shot.json" >/dev/null
  run="$out/$row"
  finetune "$bin" "$ckpt" "$out/pairs" "$out/val" "$run" "$@"
  "$bin" eval --checkpoint "$run/best" --data "$bench/test" --json "$out/${row}_fine_tuned.json" >/dev/null
done
python3 - "$proto" "$out" $rows <<'PY'
import json, re, sys
proto, out, rows = sys.argv[1], sys.argv[2], sys.argv[3:]
# The test scenes, in the order of benchmark.sh's table.
scenes = ["mb2001_venus", "mb2003_teddy", "mb2003_cones", "eth3d_terrace"]
def scored(j):
    per = dict((n, m) for n, m in j["scenes"])
    m = j["mean"]
    return " | ".join(f"{per[s]['rmse']:.2f} / {per[s]['bad2']:.1f}" for s in scenes) + \
        f" | {m['rmse']:.2f} | {m['epe']:.2f} | {m['bad2']:.1f}"
o = json.load(open(f"{out}/const_oracle.json"))
oracle = o["mean"]["epe"]
lines = ["| Method | " + " | ".join(f"{s} RMSE / bad-2" for s in scenes) + " | mean RMSE | mean EPE | mean bad-2 | matching |",
         "|---|" + "---|" * (len(scenes) + 4),
         f"| constant: mean true disparity (oracle) | {scored(o)} | - |"]
names = {"only_smn": "Only SMN", "stn_smn": "STN + SMN", "stnf_smn": "STN(F) + SMN", "stnf_smn_aux": "STN(F) + SMN(aux) (full)"}
for row in rows:
    cfg = open(f"{proto}/ablate/{row}/best/config.toml").read()
    fit = re.search(r"^nir_fit = (\w+)", cfg, re.M)
    name = names.get(row, row) + (", colour fit" if fit and fit.group(1) == "true" else ", no colour fit")
    for kind, label in [("zero_shot", "procedural protocol, zero-shot"), ("fine_tuned", "+ fine-tuned on the unlabeled test pairs")]:
        j = json.load(open(f"{out}/{row}_{kind}.json"))
        ok = "yes" if j["mean"]["epe"] < oracle else "no"
        lines.append(f"| {name}, {label} | {scored(j)} | {ok} |")
open(f"{out}/finetune.md", "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
PY
echo "table: $out/finetune.md"
