#!/usr/bin/env bash
# The whole GPU check in one command (issue 16), for the few minutes a GPU is lent. It fails loudly,
# naming the step, and writes OUT/gpu_check.json (every step: status, seconds, and the bench JSON) and
# OUT/gpu_check.md (the table for the README).
#
#   scripts/gpu_check.sh [--cpu] [OUT]        (default OUT: $OUT if set, else checkpoints/gpu_check)
#
# Steps: CUDA is seen; the CUDA-relevant tests (tests/on_device.rs and tests/device.rs with
# XSTEREO_TEST_DEVICE=cuda); `bench` at the paper preset, 512x384, batch 16 (the paper's) and batch 1,
# and Only SMN at batch 1 (SMN-alone inference); 50 paper-preset training iterations on CUDA, then a
# resume to 60; `infer` of a real VIS/NIR pair from that checkpoint on CUDA and on the CPU (the
# checkpoint's CUDA -> CPU trip; the tests check both ways), compared; the PyTorch reference on the same
# GPU where python3 has torch. `--cpu` is the dry run: the same steps on the CPU at tiny sizes.
#
# Binaries: $XSTEREO_BIN (default target/release/xstereo) and $XSTEREO_TEST_BINS (space-separated test
# executables, default: `cargo test --release --test on_device --test device` where cargo exists). On a
# GPU machine without cargo: build here, copy the stripped binaries into a folder .git/info/exclude
# ignores, and point LD_LIBRARY_PATH at the machine's PyTorch lib/ folder (README, "GPU").
set -uo pipefail
cd "$(dirname "$0")/.."
mode=cuda
if [[ "${1:-}" == "--cpu" ]]; then mode=cpu; shift; fi
out="${1:-${OUT:-checkpoints/gpu_check}}"
mkdir -p "$out"
bin="${XSTEREO_BIN:-target/release/xstereo}"
if [[ ! -x "$bin" ]]; then
  echo "gpu_check: no xstereo binary at $bin (set XSTEREO_BIN)" >&2
  exit 1
fi
records="$out/steps.jsonl"
: > "$records"

# step NAME CMD...: runs CMD with its output in OUT/NAME.log; stops the check if it fails.
step() {
  local name=$1; shift
  local t0 t1
  t0=$(date +%s.%N)
  if "$@" > "$out/$name.log" 2>&1; then
    t1=$(date +%s.%N)
    python3 -c 'import json,sys; print(json.dumps({"step": sys.argv[1], "status": "ok", "seconds": round(float(sys.argv[3]) - float(sys.argv[2]), 2)}))' \
      "$name" "$t0" "$t1" >> "$records"
    echo "gpu_check: $name ok"
  else
    echo "{\"step\": \"$name\", \"status\": \"failed\"}" >> "$records"
    echo "gpu_check: step '$name' FAILED; its output ($out/$name.log) ends:" >&2
    tail -20 "$out/$name.log" >&2
    exit 1
  fi
}

if [[ $mode == cuda ]]; then
  dev=cuda
  paper=(--config configs/paper.toml --size 512x384)
  b16=(--set train.batch=16 --iters 5 --warmup 2)
  b1=(--set train.batch=1 --iters 10 --warmup 3)
  run=(--config configs/paper.toml --set train.iterations=50 --set train.warmup_iterations=10
       --set train.batch=16 --set data.procedural_count=800 --set data.workers=12 --set data.prefetch=24
       --set train.checkpoint_every=25 --set train.sample_every=50)
  more=60
else
  dev=cpu
  paper=(--config configs/tiny.toml --size 64x64)
  b16=(--set train.batch=2 --iters 1 --warmup 0)
  b1=(--set train.batch=1 --iters 1 --warmup 0)
  run=(--config configs/tiny.toml --set train.iterations=4 --set train.warmup_iterations=1)
  more=6
fi

# One tiny iteration on the device: fails with "libtorch sees 0 CUDA device(s)" where CUDA is not seen.
step cuda_visible "$bin" --device "$dev" bench --config configs/tiny.toml --iters 1 --warmup 0
if [[ -n "${XSTEREO_TEST_BINS:-}" ]]; then
  for t in $XSTEREO_TEST_BINS; do
    step "tests_$(basename "$t" | cut -d- -f1)" env XSTEREO_TEST_DEVICE="$dev" "$t" --test-threads 1
  done
elif command -v cargo >/dev/null; then
  eval "$(scripts/libtorch.sh --env)"
  step tests env XSTEREO_TEST_DEVICE="$dev" cargo test --release --test on_device --test device
else
  echo "gpu_check: no cargo and no XSTEREO_TEST_BINS: the tests cannot run" >&2
  exit 1
fi
step bench_b16 sh -c "\"$bin\" --device $dev bench ${paper[*]} ${b16[*]} > \"$out/bench_b16.json\""
step bench_b1 sh -c "\"$bin\" --device $dev bench ${paper[*]} ${b1[*]} > \"$out/bench_b1.json\""
step bench_smn_b1 sh -c "\"$bin\" --device $dev bench ${paper[*]} --overlay configs/ablations/only_smn.toml ${b1[*]} > \"$out/bench_smn_b1.json\""
# The same two benches with bf16 forward passes (train.precision; fp32 weights).
step bench_b16_bf16 sh -c "\"$bin\" --device $dev bench ${paper[*]} ${b16[*]} --set train.precision=bf16 > \"$out/bench_b16_bf16.json\""
step bench_b1_bf16 sh -c "\"$bin\" --device $dev bench ${paper[*]} ${b1[*]} --set train.precision=bf16 > \"$out/bench_b1_bf16.json\""
rm -rf "$out/run"
step train "$bin" --device "$dev" train "${run[@]}" --out "$out/run" --quiet
step resume "$bin" --device "$dev" train --resume "$out/run" --set train.iterations=$more --quiet
pair=../shared/data/cross_spectral/indoor_rgbnir
if [[ -f $pair/left.png ]]; then
  step infer_device "$bin" --device "$dev" infer "$pair/left.png" "$pair/right.png" -o "$out/disp_device.pfm" --checkpoint "$out/run"
  step infer_cpu "$bin" --device cpu infer "$pair/left.png" "$pair/right.png" -o "$out/disp_cpu.pfm" --checkpoint "$out/run"
  step infer_compare python3 - "$out/disp_device.pfm" "$out/disp_cpu.pfm" <<'PY'
import struct, sys
def pfm(p):
    f = open(p, "rb"); f.readline(); w, h = map(int, f.readline().split()); s = float(f.readline())
    return struct.unpack(("<" if s < 0 else ">") + "f" * (w * h), f.read(4 * w * h))
a, b = pfm(sys.argv[1]), pfm(sys.argv[2])
d = max(abs(x - y) for x, y in zip(a, b))
print(f"max |disparity(device) - disparity(cpu)| = {d:.5f} px")
sys.exit(0 if d < 0.05 else 1)
PY
else
  echo "gpu_check: $pair is absent: no real pair to infer" >&2
fi
if [[ $mode == cuda ]] && python3 -c 'import torch; assert torch.cuda.is_available()' 2>/dev/null; then
  step pytorch_b16 sh -c "python3 scripts/pytorch_reference.py --device cuda --width 1 --size 512x384 --batch 16 --iters 5 --warmup 2 > \"$out/pytorch_b16.json\""
  step pytorch_b1 sh -c "python3 scripts/pytorch_reference.py --device cuda --width 1 --size 512x384 --batch 1 --iters 10 --warmup 3 > \"$out/pytorch_b1.json\""
fi

python3 - "$out" "$mode" <<'PY'
import json, os, sys
out, mode = sys.argv[1], sys.argv[2]
load = lambda n: json.load(open(f"{out}/{n}.json")) if os.path.exists(f"{out}/{n}.json") else None
steps = [json.loads(l) for l in open(f"{out}/steps.jsonl")]
names = ["bench_b16", "bench_b1", "bench_smn_b1", "bench_b16_bf16", "bench_b1_bf16", "pytorch_b16", "pytorch_b1"]
b16, b1, smn, b16h, b1h, pt16, pt1 = (load(n) for n in names)
json.dump({"mode": mode, "steps": steps, **{n: load(n) for n in names}}, open(f"{out}/gpu_check.json", "w"), indent=1)
ms = lambda s: f"{1000 * s:.1f} ms"
rows = ["| measure | xstereo | PyTorch eager | ratio |", "|---|---|---|---|"]
def row(name, x, p, f=ms):
    rows.append(f"| {name} | {f(x)} | {f(p) if p is not None else '-'} | {x / p:.2f} |" if p else f"| {name} | {f(x)} | - | - |")
row(f"iteration, batch {b16['batch']}, {b16['size']}", b16["iteration_s"], pt16 and pt16["iteration_s"])
for k in ["d", "g", "smn", "aux"]:
    row(f"  step {k}, batch {b16['batch']}", b16["steps_s"][k], pt16 and pt16["steps_s"][k])
row(f"iteration, batch 1", b1["iteration_s"], pt1 and pt1["iteration_s"])
row("inference, full method (STN x2 + SMN), batch 1", b1["infer_s"], pt1 and pt1["infer_s"])
row("inference, SMN alone, batch 1", smn["infer_s"], None)
rows.append(f"| iteration, batch {b16['batch']}, bf16 (ratio: fp32 / bf16 = speed-up) | {ms(b16h['iteration_s'])} | | {b16['iteration_s'] / b16h['iteration_s']:.2f}x |")
rows.append(f"| inference, full method, batch 1, bf16 (speed-up) | {ms(b1h['infer_s'])} | | {b1['infer_s'] / b1h['infer_s']:.2f}x |")
mib = lambda v: "-" if v is None else f"{v:.0f} MiB"
rows.append(f"| peak GPU memory, batch {b16['batch']} | {mib(b16.get('peak_gpu_mib'))} | {mib(pt16 and pt16.get('peak_gpu_mib'))} | |")
rows.append(f"| peak GPU memory, batch 1 | {mib(b1.get('peak_gpu_mib'))} | {mib(pt1 and pt1.get('peak_gpu_mib'))} | |")
# The paper's schedule: 25 epochs (15 warm-up + 10 full) of 40,000 pairs at batch 16, timed here as
# full iterations throughout (an upper bound: warm-up iterations skip steps 3 and 4).
its = 25 * 40000 / 16
rows.append(f"| the paper's schedule (25 epochs of 40,000 pairs, batch 16) | {its * b16['iteration_s'] / 3600:.1f} h (upper bound) | | |")
md = f"Device: {b16['device']}; mode {mode}.\n\n" + "\n".join(rows) + "\n"
open(f"{out}/gpu_check.md", "w").write(md)
print(md)
PY
echo "gpu_check: all steps passed; $out/gpu_check.json, $out/gpu_check.md"
