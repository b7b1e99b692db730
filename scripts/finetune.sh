# Sourced by scripts/finetune_real.sh and scripts/real_nir.sh: fine-tuning without labels on a new
# rig's pairs (`train --init`: a checkpoint's weights, fresh optimisers, pools and schedule), 300
# iterations with no warm-up, validated every 50 on pairs with ground truth (the best kept in
# RUN/best/). A RUN that has a config already is resumed instead, so an interrupted script goes on.
# Usage: finetune BIN CHECKPOINT TRAIN_DIR VAL_DIR RUN [--set KEY=VALUE ...]
finetune() {
  local bin="$1" ckpt="$2" train="$3" val="$4" run="$5"
  if [[ -f "$run/config.toml" ]]; then "$bin" train --resume "$run" --quiet; else
    "$bin" train --init "$ckpt" --config "$ckpt/config.toml" --set data.format=folder --set "data.root=$train" \
      --set data.val=folder --set "data.val_root=$val" --set train.iterations=300 \
      --set train.warmup_iterations=0 --set train.val_every=50 --set train.checkpoint_every=50 "${@:6}" \
      --out "$run" --quiet
  fi
}
