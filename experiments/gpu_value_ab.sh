#!/usr/bin/env bash
# One-GPU value A/B on a shipped checkpoint's frozen encoder and world model, then the closed loop of one variant:
#   1. regenerate the dataset with the data command of the GPU pick/place/stack checkpoints (EPISODES, batch 256,
#      shards of 256, front camera; not drawer's CPU one); experiments.color_augment reports whether the digest
#      matches (on 2026-12-22 it did not: same config and seed, other shard checksums);
#   2. experiments.color_augment trains the value variants (AUGMENT colour-augmentation shares crossed with
#      DIST_WEIGHTS distance-pair weights; the checkpoint's own config otherwise) and scores them offline;
#   3. the closed loop (select, K = 64, CL_EPISODES held-out-paraphrase episodes) of the checkpoint with its value
#      swapped for VARIANT's (experiments.common.link_agent_dir), and the variant's value stage packed into $OUT.
# Usage (GPU machine, repo root): JVF_GIT_REV=<HEAD> ENV=pick DIST_WEIGHTS=0,1 VARIANT=aug_0.5_dist1 \
#   bash experiments/gpu_value_ab.sh
# Before the first call: ../shared/tools/device-wheels.sh && python -m experiments.slim_device_wheels (fits 64 MiB).
set -u
TAG=gpu_value_ab
. experiments/gpu_lib.sh
ENV=${ENV:-pick}; VARIANT=${VARIANT:-aug_0.5_dist1}
T=.jvf_text/minilm_table.npz; D=/tmp/data/$ENV; W=/tmp/value_ab/$ENV; A=/tmp/agent/$ENV
[ -f "$D/manifest.json" ] || step data "${DATA_S:-150}" python3 -m jvf.data generate --env "$ENV" \
  --episodes "${EPISODES:-2048}" --batch 256 --shard-episodes 256 --camera front --out "$D" --no-progress \
  --log-fraction 0.004 --log-dir "$OUT/mcap"
step value_ab "${AB_S:-300}" python3 -m experiments.color_augment --ckpt "checkpoints/$ENV" --data "$D" \
  --augment "${AUGMENT:-0.5}" --distance-weights "${DIST_WEIGHTS:-0,1}" --work "$W" --text-table "$T" --no-progress \
  --out "$OUT/value_ab_${ENV}_gpu.json"
[ -f "$W/$VARIANT/value/latest" ] || echo "[$TAG] no value stage in $W/$VARIANT (is VARIANT one of the variants?)"
[ -f "$W/$VARIANT/value/latest" ] &&
  python3 -c "from experiments.common import link_agent_dir as l; l('checkpoints/$ENV', {'value': '$W/$VARIANT/value'}, '$A')" &&
  step closed_loop "${CL_S:-150}" python3 -m experiments.closed_loop --ckpt "$A" --env "$ENV" --planners select \
  --episodes "${CL_EPISODES:-100}" --batch 50 --candidate-batch 16 --text-table "$T" \
  --out "$OUT/closed_loop_${ENV}_${VARIANT}_gpu.json"
tar -cf "$OUT/value_${VARIANT}.tar" -C "$W" "$VARIANT/value" "$VARIANT/manifest.json" 2>/dev/null
tar -cf "$OUT/logs.tar" -C "$OUT" $(cd "$OUT" && ls -d *.log mcap 2>/dev/null) && rm -rf "$OUT"/*.log "$OUT/mcap"
ls -la "$OUT"
