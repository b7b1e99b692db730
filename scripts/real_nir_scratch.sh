#!/usr/bin/env bash
# Learning to match real NIR from scratch (README "Real NIR appearance", E63-E65): cpu-small trained
# without any procedural pretraining on the unlabeled training pairs of scripts/real_nir_data.sh (by
# default 40 fields per training image: 1,200 pairs), each row's checkpoint chosen on the 11
# validation pairs and reported on the 11 test pairs. Rows (REAL_NIR_ROWS picks and orders them):
#   only_smn        Only SMN with cpu-small's per-image colour fit (loss.nir_fit)
#   only_smn_nofit  the paper's Only SMN: the raw VIS left view against the NIR right view
#   full            the full method, the translator's steps on every iteration (train.stn_every = 1)
#   full_nofit      the same without the fit: the SMN's NIR term against the fake NIR alone (the paper's)
#   control         Only SMN on the VIS/VIS pairs (same spectrum), the plain loss
#   full_wide       `full` with a translator (and discriminators) twice as wide (model.stn_width = 0.25)
#   full_nogan      `full` with the translator's adversarial, cycle and reconstruction terms at weight 0:
#                   the translator is trained by the auxiliary loss alone, through the SMN's disparity
#   full_truth      an oracle control, not a method: `full` with step 4 warping by the training pairs'
#                   true disparities (loss.aux_disparity = "truth"), so the translator is trained on
#                   exactly aligned real NIR; the SMN still learns from images alone
#   full_truth_sup  a second oracle control: `full_truth` with the translator's adversarial, cycle and
#                   reconstruction terms at weight 0, so the translator is trained by the auxiliary loss
#                   alone, in effect supervised by the aligned real NIR
# Beside them: the two constants, StereoSGBM on VIS/NIR, on the left view's true NIR, on its NIR by the
# cubic RGB->NIR model and on VIS/VIS, and for each full-method row StereoSGBM on its fake NIR of the
# left view and that fake NIR's L1 and SSIM against the left view's true NIR. Every row has the same
# SMN steps (train.iterations, default 1,500).
# A row that finished is not retrained; one that was interrupted is resumed.
# Usage: scripts/real_nir_scratch.sh OUT [--seed N] [extra settings of every row, e.g. --set
#        train.iterations=800]. REAL_NIR_FIELDS=N (default 40) as in real_nir_data.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:?usage: scripts/real_nir_scratch.sh OUT [--seed N] [--set ...]}"
shift
seed=0
if [[ "${1:-}" == "--seed" ]]; then seed="$2"; shift 2; fi
eval "$(scripts/libtorch.sh --env)"
cargo build --release --quiet
bin=target/release/xstereo
source scripts/real_nir_data.sh
[[ -d "$out/nir/test" ]] || real_nir_data "$bin" "$out" "${REAL_NIR_FIELDS:-40}"
rows="${REAL_NIR_ROWS:-only_smn only_smn_nofit full full_nofit control}"
# The full method's settings, and the translator's adversarial, cycle and reconstruction terms off.
full=(--overlay configs/ablations/stnf_smn_aux.toml --set train.stn_every=1)
nogan=(--set loss.lambda_a=0 --set loss.lambda_c=0 --set loss.lambda_r=0)
for row in $rows; do
  spectrum=nir train="$out/nir/train"
  case "$row" in
    only_smn) extra=(--overlay configs/ablations/only_smn.toml) ;;
    only_smn_nofit) extra=(--overlay configs/ablations/only_smn.toml --set loss.nir_fit=false) ;;
    full) extra=("${full[@]}") ;;
    full_nofit) extra=("${full[@]}" --set loss.nir_fit=false) ;;
    full_wide) extra=("${full[@]}" --set model.stn_width=0.25) ;;
    full_nogan) extra=("${full[@]}" "${nogan[@]}") ;;
    full_truth) extra=("${full[@]}" --set loss.aux_disparity=truth) ;;
    full_truth_sup) extra=("${full[@]}" --set loss.aux_disparity=truth "${nogan[@]}") ;;
    control) spectrum=vis train="$out/vis/train"; extra=(--overlay configs/ablations/only_smn.toml --set loss.nir_fit=false) ;;
    *) echo "real_nir_scratch: unknown row $row" >&2; exit 1 ;;
  esac
  if [[ "$row" == full_truth* ]]; then
    train="$out/nir_truth/train"
    [[ -d "$train" ]] || real_nir_truth "$bin" "$out" "${REAL_NIR_FIELDS:-40}"
  fi
  run="$out/$row"
  if [[ ! -f "$run/train_seconds" ]]; then # train_seconds: the row finished (its minutes, for the table)
    t0=$(date +%s)
    if [[ -f "$run/config.toml" ]]; then "$bin" train --resume "$run" --quiet; else
      "$bin" train --config configs/cpu-small.toml "${extra[@]}" --seed "$seed" --set data.format=folder \
        --set "data.root=$train" --set data.val=folder --set "data.val_root=$out/$spectrum/val" \
        --set train.iterations=1500 --set train.val_every=100 "$@" --out "$run" --quiet
    fi
    echo $(( $(date +%s) - t0 )) > "$run/train_seconds"
  fi
  "$bin" eval --checkpoint "$run/best" --data "$out/$spectrum/test" --json "$out/$row.json" >/dev/null
done
# The references (the constants, StereoSGBM on VIS/NIR, on the left view's true NIR and on VIS/VIS) and
# a same-spectrum matcher on each full-method row's translation (real_nir_data.sh).
real_nir_references "$bin" "$out" "$out/$(set -- $rows; echo "$1")/best"
for row in $rows; do [[ "$row" != full* ]] || real_nir_fake_nir "$bin" "$out" "$row"; done
"$venv/bin/python" - "$out" $rows <<'PY'
import json, sys
from pathlib import Path
out, rows = Path(sys.argv[1]), sys.argv[2:]
mean = lambda f: json.load(open(out / f))["mean"]
untrained, oracle = mean("const_untrained.json"), mean("const_oracle.json")
ntrain = sum(1 for _ in (out / "nir/train").iterdir())
names = {"only_smn": "Only SMN, with the colour fit (cpu-small)", "only_smn_nofit": "Only SMN, no fit (the paper's)",
         "full": "STN(F) + SMN(aux), the full method, with the fit", "full_nofit": "STN(F) + SMN(aux), the full method, no fit (the paper's)",
         "control": "Only SMN, same-spectrum control",
         "full_wide": "STN(F) + SMN(aux), the full method, with the fit, the translator twice as wide",
         "full_nogan": "STN(F) + SMN(aux), the full method, with the fit, the translator by the auxiliary loss alone",
         "full_truth_sup": "oracle control: step 4 warped by the true disparity, the translator trained by the auxiliary loss alone",
         "full_truth": "oracle control: the full method with the fit, step 4 warped by the true disparity"}
lines = [f"From scratch on {ntrain} unlabeled training pairs; 11 test pairs.", "",
         "| Method | right view | test EPE (px) | RMSE | bad-2 (%) | bad-3 (%) | matching | best at step (validation EPE) | training |",
         "|---|---|---|---|---|---|---|---|---|"]
def row(name, right, m, const=False, best="-", time="-"):
    ok = "-" if const else ("yes" if m["epe"] < oracle["epe"] else "no")
    lines.append(f"| {name} | {right} | {m['epe']:.2f} | {m['rmse']:.2f} | {m['bad2']:.1f} | {m['bad3']:.1f} | {ok} | {best} | {time} |")
row("constant: untrained network (eta W)", "NIR", untrained, True)
row("constant: mean true disparity (oracle)", "NIR", oracle, True)
row("StereoSGBM", "NIR", mean("sgbm_nir.json"))
for r in rows:
    b = json.load(open(out / r / "best" / "val.json"))
    secs = int((out / r / "train_seconds").read_text())
    row(names[r], "VIS (same spectrum)" if r == "control" else "NIR", mean(f"{r}.json"),
        best=f"{b['step']:,} ({b['val_epe']:.2f})", time=f"{secs / 60:.1f} min")
for r in rows:
    if r.startswith("full"):
        row(f"StereoSGBM on the fake NIR of the left view ({names[r]})", "NIR", mean(f"sgbm_fake_nir_{r}.json"))
row("StereoSGBM on the left view's true NIR (a perfect translator)", "NIR", mean("sgbm_true_nir.json"))
row("StereoSGBM on the left view's NIR by the cubic RGB->NIR model (supervised, per pixel)", "NIR", mean("sgbm_cubic_nir.json"))
row("StereoSGBM", "VIS (same spectrum)", mean("sgbm_vis.json"))
trans = [r for r in rows if r.startswith("full")]
if trans:
    lines += ["", "| Left view as NIR (test pairs) | L1 to the left view's true NIR | SSIM |", "|---|---|---|"]
    for r in trans:
        t = json.load(open(out / f"translation_{r}.json"))
        lines.append(f"| fake NIR, {names[r]} | {t[0]['l1']:.3f} | {t[0]['ssim']:.3f} |")
    for m in t[1:]:
        lines.append(f"| {m['method']} | {m['l1']:.3f} | {m['ssim']:.3f} |")
# Each row's validation curve (metrics.jsonl records of kind "val").
curves = {}
for r in rows:
    recs = [json.loads(l) for l in open(out / r / "metrics.jsonl")]
    curves[r] = {v["step"]: v["val_epe"] for v in recs if v.get("kind") == "val"}
steps = sorted(set().union(*[c.keys() for c in curves.values()]))
lines += ["", "| validation EPE px, step | " + " | ".join(f"{s:,}" for s in steps) + " |", "|---|" + "---|" * len(steps)]
for r in rows:
    lines.append(f"| {r} | " + " | ".join(f"{curves[r][s]:.2f}" if s in curves[r] else "-" for s in steps) + " |")
(out / "real_nir_scratch.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
echo "table: $out/real_nir_scratch.md"
