#!/usr/bin/env bash
# The protocol's models on stereo pairs whose NIR is real (README "Real NIR appearance"): the pairs of
# scripts/real_nir_data.sh (the 52 pixel-aligned EPFL RGB/NIR pairs, the real NIR image the right view,
# the RGB image warped by a known disparity field the left; 30 unlabeled training pairs, 11 validation
# and 11 test pairs). Unlike `simulate render`'s cubic rendering, this NIR is not a per-pixel function of
# the RGB, so no colour fit can represent it exactly: what a translator must learn here is real.
# Rows, all on the 11 test pairs: the two constants, StereoSGBM on VIS/NIR, on the left view's true NIR
# (a perfect translator), on its NIR by the cubic model and on VIS/VIS (same spectrum); Only SMN and
# the full method of PROTOCOL_OUT zero-shot and fine-tuned, the full method twice: with its own config
# (the translator's steps 1, 2 and 4 on every k-th iteration, train.stn_every) and with them on every
# iteration (stn_every = 1, the paper's; E61); StereoSGBM on each fine-tuned full method's fake NIR of the left view, and that fake
# NIR's L1 and SSIM against the left view's true NIR (`eval --format aligned`); and the protocol's
# same-spectrum control fine-tuned on the VIS/VIS training pairs. Every fine-tuning has 300 SMN steps.
# Usage: scripts/real_nir.sh PROTOCOL_OUT OUT [extra settings of every fine-tuning, e.g.
#        --set train.iterations=200]; PROTOCOL_OUT from scripts/protocol.sh. REAL_NIR_FIELDS=N makes
#        N training pairs from each of the 30 training images, each with its own field (seed 8; the
#        validation and test pairs stay as they are): more geometry, the same appearance (E62).
set -euo pipefail
cd "$(dirname "$0")/.."
proto="${1:?usage: scripts/real_nir.sh PROTOCOL_OUT OUT [--set ...]}"
out="${2:?usage: scripts/real_nir.sh PROTOCOL_OUT OUT [--set ...]}"
shift 2
aligned="../shared/data/aligned_rgbnir/epfl_country"
for f in "$proto/ablate/only_smn/best" "$proto/ablate/stnf_smn_aux/best" "$proto/same_spectrum/best" "$aligned"; do
  [[ -e "$f" ]] || { echo "real_nir: $f is absent (run scripts/protocol.sh first; the aligned pairs are in ../shared/data)" >&2; exit 1; }
done
eval "$(scripts/libtorch.sh --env)"
cargo build --release --quiet
bin=target/release/xstereo
source scripts/real_nir_data.sh
real_nir_data "$bin" "$out" "${REAL_NIR_FIELDS:-1}"
source scripts/finetune.sh
tune() { # CHECKPOINT SPECTRUM RUN [--set ...]
  finetune "$bin" "$1" "$out/$2/train" "$out/$2/val" "$3" "${@:4}"
}
for row in only_smn stnf_smn_aux; do
  ckpt="$proto/ablate/$row/best"
  "$bin" eval --checkpoint "$ckpt" --data "$out/nir/test" --json "$out/${row}_zero_shot.json" >/dev/null
  tune "$ckpt" nir "$out/$row" "$@"
  "$bin" eval --checkpoint "$out/$row/best" --data "$out/nir/test" --json "$out/${row}_fine_tuned.json" >/dev/null
done
tune "$proto/ablate/stnf_smn_aux/best" nir "$out/stnf_smn_aux_every1" --set train.stn_every=1 "$@"
"$bin" eval --checkpoint "$out/stnf_smn_aux_every1/best" --data "$out/nir/test" \
  --json "$out/stnf_smn_aux_every1_fine_tuned.json" >/dev/null
"$bin" eval --checkpoint "$proto/same_spectrum/best" --data "$out/vis/test" --json "$out/same_spectrum_zero_shot.json" >/dev/null
tune "$proto/same_spectrum/best" vis "$out/same_spectrum" "$@"
"$bin" eval --checkpoint "$out/same_spectrum/best" --data "$out/vis/test" --json "$out/same_spectrum_fine_tuned.json" >/dev/null
# The references (the constants, StereoSGBM on VIS/NIR, on the left view's true NIR, on its cubic NIR and
# on VIS/VIS) and a same-spectrum matcher on each fine-tuned full method's translation (real_nir_data.sh).
real_nir_references "$bin" "$out" "$proto/ablate/only_smn/best"
for row in stnf_smn_aux stnf_smn_aux_every1; do real_nir_fake_nir "$bin" "$out" "$row"; done
"$venv/bin/python" - "$out" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
untrained, oracle = (json.load(open(out / f"const_{c}.json"))["mean"] for c in ["untrained", "oracle"])
ntrain = sum(1 for _ in (out / "nir/train").iterdir())
lines = ["| Method | right view | test EPE (px) | RMSE | bad-2 (%) | bad-3 (%) | matching |", "|---|---|---|---|---|---|---|"]
def row(name, right, m, const=False):
    ok = "-" if const else ("yes" if m["epe"] < oracle["epe"] else "no")
    lines.append(f"| {name} | {right} | {m['epe']:.2f} | {m['rmse']:.2f} | {m['bad2']:.1f} | {m['bad3']:.1f} | {ok} |")
row("constant: untrained network (eta W)", "NIR", untrained, True)
row("constant: mean true disparity (oracle)", "NIR", oracle, True)
row("StereoSGBM", "NIR", json.load(open(out / "sgbm_nir.json"))["mean"])
names = {"only_smn": "Only SMN", "stnf_smn_aux": "STN(F) + SMN(aux), the full method"}
for r in ["only_smn", "stnf_smn_aux"]:
    for kind, label in [("zero_shot", "procedural protocol, zero-shot"), ("fine_tuned", f"+ fine-tuned on the {ntrain} unlabeled training pairs")]:
        row(f"{names[r]}, {label}", "NIR", json.load(open(out / f"{r}_{kind}.json"))["mean"])
import re
k = re.search(r"stn_every\s*=\s*(\d+)", (out / "stnf_smn_aux" / "config.toml").read_text())
k = k.group(1) if k else "1"
row("STN(F) + SMN(aux), the full method, + fine-tuned with the translator's steps on every iteration", "NIR",
    json.load(open(out / "stnf_smn_aux_every1_fine_tuned.json"))["mean"])
for r, label in [("stnf_smn_aux", f"the full method's fake NIR (fine-tuned, translator on every {k}th)"),
                 ("stnf_smn_aux_every1", "the full method's fake NIR (fine-tuned, translator on every iteration)")]:
    row(f"StereoSGBM on {label} of the left view", "NIR", json.load(open(out / f"sgbm_fake_nir_{r}.json"))["mean"])
row("StereoSGBM on the left view's true NIR (a perfect translator)", "NIR", json.load(open(out / "sgbm_true_nir.json"))["mean"])
row("StereoSGBM on the left view's NIR by the cubic RGB->NIR model (supervised, per pixel)", "NIR", json.load(open(out / "sgbm_cubic_nir.json"))["mean"])
row("StereoSGBM", "VIS (same spectrum)", json.load(open(out / "sgbm_vis.json"))["mean"])
for kind, label in [("zero_shot", "zero-shot"), ("fine_tuned", f"+ fine-tuned on the {ntrain} VIS/VIS training pairs")]:
    row(f"Only SMN, same-spectrum control, {label}", "VIS (same spectrum)", json.load(open(out / f"same_spectrum_{kind}.json"))["mean"])
lines += ["", "| Left view as NIR (test pairs) | L1 to the left view's true NIR | SSIM |", "|---|---|---|"]
for r, label in [("stnf_smn_aux", f"fake NIR, full method fine-tuned (translator on every {k}th)"),
                 ("stnf_smn_aux_every1", "fake NIR, full method fine-tuned (translator on every iteration)")]:
    t = json.load(open(out / f"translation_{r}.json"))
    lines.append(f"| {label} | {t[0]['l1']:.3f} | {t[0]['ssim']:.3f} |")
for m in t[1:]:
    lines.append(f"| {m['method']} | {m['l1']:.3f} | {m['ssim']:.3f} |")
lines.append("")
for r in ["only_smn", "stnf_smn_aux", "stnf_smn_aux_every1", "same_spectrum"]:
    best = json.load(open(out / r / "best" / "val.json"))
    lines.append(f"- {r}: best validation at step {best['step']} (validation EPE {best['val_epe']:.3f})")
(out / "real_nir.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
echo "table: $out/real_nir.md"
