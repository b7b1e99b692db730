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
