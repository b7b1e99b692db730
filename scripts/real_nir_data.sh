# Sourced by scripts/real_nir.sh and scripts/real_nir_scratch.sh: the stereo pairs with real NIR
# (README "Real NIR appearance"), made by `xstereo simulate aligned` from the 52 pixel-aligned EPFL
# RGB/NIR pairs: the real NIR image is the right view, the RGB image warped by a known disparity field
# the left (seed 7, 128x128), and the same pairs with a VIS right view (the same-spectrum control).
# They are split by their index i in key order, never by their scores: i % 5 == 0 test (11 pairs),
# i % 5 == 1 validation (11, with ground truth: they choose the checkpoint), the rest (30) the
# unlabeled training pairs (images only). With FIELDS > 1, each training image gives FIELDS pairs,
# each with its own field (seed 8; the validation and test pairs stay as they are): more geometry,
# the same appearance (E62).
# Usage: real_nir_data BIN OUT FIELDS  ->  OUT/{nir,vis}/{train,val,test}
real_nir_data() {
  local bin="$1" out="$2" fields="$3" aligned="../shared/data/aligned_rgbnir/epfl_country"
  [[ -d "$aligned" ]] || { echo "real_nir: $aligned is absent (it is in ../shared/data)" >&2; return 1; }
  mkdir -p "$out"
  local right all i s n key f
  for right in nir vis; do
    all="$out/all_$right"
    [[ -d "$all" ]] || "$bin" simulate aligned --data "$aligned" --size 128x128 --seed 7 --right "$right" --out "$all" >/dev/null
    rm -rf "$out/$right" "$out/aligned_train"
    mkdir -p "$out/aligned_train"
    i=0
    for s in "$all"/*/; do
      n=$(basename "$s")
      case $((i % 5)) in
        0) mkdir -p "$out/$right/test"; cp -r "$s" "$out/$right/test/" ;;
        1) mkdir -p "$out/$right/val"; cp -r "$s" "$out/$right/val/" ;;
        *) if (( fields > 1 )); then
             key="${n#"$(basename "$aligned")_"}"
             for f in "$aligned/${key}"_rgb.* "$aligned/${key}"_nir.*; do ln -s "$(realpath "$f")" "$out/aligned_train/"; done
           else
             mkdir -p "$out/$right/train/$n"; cp "$s/left.png" "$s/right.png" "$out/$right/train/$n/"
           fi ;;
      esac
      i=$((i + 1))
    done
    if (( fields > 1 )); then
      "$bin" simulate aligned --data "$out/aligned_train" --size 128x128 --seed 8 --fields "$fields" --right "$right" \
        --out "$out/$right/train" >/dev/null
      rm -f "$out/$right"/train/*/disp.pfm "$out/$right"/train/*/left_nir.png
    fi
  done
}

# The same training pairs with their true disparities kept (OUT/nir_truth/train), for the oracle-control
# row that warps the auxiliary loss with the truth (loss.aux_disparity = "truth"); run after
# real_nir_data BIN OUT FIELDS with the same FIELDS (> 1), whose OUT/aligned_train it reads.
# Usage: real_nir_truth BIN OUT FIELDS
real_nir_truth() {
  local bin="$1" out="$2" fields="$3"
  (( fields > 1 )) || { echo "real_nir_truth: needs FIELDS > 1" >&2; return 1; }
  rm -rf "$out/nir_truth"
  "$bin" simulate aligned --data "$out/aligned_train" --size 128x128 --seed 8 --fields "$fields" --right nir \
    --out "$out/nir_truth/train" >/dev/null
  rm -f "$out"/nir_truth/train/*/left_nir.png
}

# The references of a table on OUT's test pairs, as JSON under OUT: the two constants every learned
# row must beat, through eval's own code (const_untrained.json: the untrained network's eta of the
# width, eta from CKPT's config; const_oracle.json: each pair's mean true disparity, an oracle), and
# StereoSGBM on VIS/NIR, on the left view's true NIR (a perfect translator), on the left view's NIR by
# the cubic RGB->NIR model (the supervised per-pixel translator, fitted on these images) and on
# VIS/VIS (sgbm_{nir,true_nir,cubic_nir,vis}.json). Also leaves OUT/aligned_test (each test pair's left
# VIS and its true NIR as an aligned pair), which real_nir_fake_nir scores the fake NIR on.
# Usage: real_nir_references BIN OUT CKPT
real_nir_references() {
  local bin="$1" out="$2" ckpt="$3" s n c
  rm -rf "$out/true_nir" "$out/aligned_test" "$out/cubic_nir"
  for s in "$out"/nir/test/*/; do
    n=$(basename "$s"); mkdir -p "$out/true_nir/$n" "$out/aligned_test" "$out/cubic_nir/vis/$n" "$out/cubic_nir/pairs/$n"
    cp "$s/left_nir.png" "$out/true_nir/$n/left.png"; cp "$s/right.png" "$s/disp.pfm" "$out/true_nir/$n/"
    cp "$s/left.png" "$out/aligned_test/${n}_rgb.png"; cp "$s/left_nir.png" "$out/aligned_test/${n}_nir.png"
    # `simulate render` renders a right view: give it the left VIS as the right view.
    cp "$s/left.png" "$out/cubic_nir/vis/$n/left.png"; cp "$s/left.png" "$out/cubic_nir/vis/$n/right.png"
    cp "$s/right.png" "$s/disp.pfm" "$out/cubic_nir/pairs/$n/"
  done
  "$bin" simulate render --input "$out/cubic_nir/vis" --out "$out/cubic_nir/rendered" >/dev/null
  for s in "$out"/cubic_nir/pairs/*/; do cp "$out/cubic_nir/rendered/$(basename "$s")/right.png" "$s/left.png"; done
  for c in untrained oracle; do
    "$bin" eval --constant "$c" --checkpoint "$ckpt" --data "$out/nir/test" --json "$out/const_$c.json" >/dev/null
  done
  source scripts/sgbm_venv.sh
  "$venv/bin/python" scripts/sgbm.py "$out/nir/test" > "$out/sgbm_nir.json"
  "$venv/bin/python" scripts/sgbm.py "$out/true_nir" > "$out/sgbm_true_nir.json"
  "$venv/bin/python" scripts/sgbm.py "$out/cubic_nir/pairs" > "$out/sgbm_cubic_nir.json"
  "$venv/bin/python" scripts/sgbm.py "$out/vis/test" > "$out/sgbm_vis.json"
}

# A same-spectrum matcher on a translation: the fake NIR of the left view of OUT's test pairs by the
# checkpoint OUT/ROW/best, StereoSGBM on it against the real NIR right view
# (sgbm_fake_nir_ROW.json), and that fake NIR against the left view's true NIR (translation_ROW.json;
# after real_nir_references, which writes OUT/aligned_test).
# Usage: real_nir_fake_nir BIN OUT ROW
real_nir_fake_nir() {
  local bin="$1" out="$2" row="$3" fake="$2/fake_nir_$3" s n
  rm -rf "$fake"
  "$bin" infer --folder "$out/nir/test" --out-dir "$fake/raw" --checkpoint "$out/$row/best" --fake-nir fake_nir.png >/dev/null
  for s in "$out"/nir/test/*/; do
    n=$(basename "$s"); mkdir -p "$fake/pairs/$n"
    cp "$fake/raw/$n.fake_nir.png" "$fake/pairs/$n/left.png"; cp "$s/right.png" "$s/disp.pfm" "$fake/pairs/$n/"
  done
  "$bin" eval --format aligned --checkpoint "$out/$row/best" --data "$out/aligned_test" --json "$out/translation_$row.json" >/dev/null
  source scripts/sgbm_venv.sh
  "$venv/bin/python" scripts/sgbm.py "$fake/pairs" > "$out/sgbm_fake_nir_$row.json"
}
