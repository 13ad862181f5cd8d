#!/usr/bin/env bash
# The one-GPU job that produces the shipped checkpoints and the GPU result files, in one device call:
#   data (MJX, batched) -> encoder -> world model -> prior -> value -> offline metrics -> closed loop -> env figures.
# Usage (on the GPU machine, repo root; $OUT collects what comes back):  [CONFIG=small] bash experiments/gpu_run.sh ENV EPISODES
# Wheels for mujoco/mjx/brax/mcap travel in .whl (../shared/tools/device-wheels.sh), the MiniLM text table in
# .jvf_text (python -m jvf.language table .jvf_text/minilm_table.npz). Each step has its own time limit so one slow
# step cannot take the others down; what a step finished is kept.
# Before the first call: ../shared/tools/device-wheels.sh && python -m experiments.slim_device_wheels (fits 64 MiB).
# CAMERA=near renders the data (and so every later closed loop of these checkpoints) from envs.scene.CAMERAS["near"].
# Pass JVF_GIT_REV=<the local HEAD> in the run command: the device's copy of .git may be stale, and every JSON,
# manifest and log records that revision.
set -u
ENV=${1:-drawer}; EPISODES=${2:-1024}; TAG=gpu_run
. experiments/gpu_lib.sh
T=.jvf_text/minilm_table.npz; D=/tmp/data/$ENV; C=${CKPT_ROOT:-gpu_checkpoints}/$ENV  # never the shipped checkpoints/
step data "${DATA_S:-140}" python3 -m jvf.data generate --env "$ENV" --episodes "$EPISODES" --batch 256 \
  --shard-episodes 256 --camera "${CAMERA:-front}" --out "$D" --no-progress --log-fraction 0.004 --log-dir "$OUT/mcap"
# SYNTH_N > 0: that many posed scenes of the env (envs.synth, the data's camera and frame size) join the value stage
# (jvf.pipeline --synth; SYNTH_S is the step's limit, SYNTH_WEIGHT the term's weight).
SY=/tmp/data/${ENV}_synth${SYNTH_N:-0}_${IMAGE_SIZE:-64}px_${CAMERA:-front}.npz
[ "${SYNTH_N:-0}" -gt 0 ] && [ ! -f "$SY" ] && step synth "${SYNTH_S:-90}" python3 -m envs.synth --env "$ENV" \
  --scenes "$SYNTH_N" --image-size "${IMAGE_SIZE:-64}" --camera "${CAMERA:-front}" --out "$SY"
[ "${SYNTH_N:-0}" -gt 0 ] && TRAIN_ARGS="${TRAIN_ARGS:-} --synth $SY --synth-weight ${SYNTH_WEIGHT:-1}"
# BUDGET caps each stage's training time (compilation excluded; a cut stage is final); BUDGET= (empty) trains the
# configured steps. The stage pauses cleanly 20 s before the step's limit; on the same warm machine, the next call
# continues it (jvf.pipeline --pause-after, exit code 3 = paused).
TRAIN_S=${TRAIN_S:-300}; BUDGET=${BUDGET-encoder=25,world_model=60,prior=30,value=35}
step train "$TRAIN_S" python3 -m jvf.pipeline --env "$ENV" --data "$D" --out "$C" --config "${CONFIG:-default}" \
  --text-table "$T" --no-progress ${BUDGET:+--budget "$BUDGET"} --pause-after $((TRAIN_S - 20)) ${TRAIN_ARGS:-}
pack() { tar -cf "$OUT/ckpt_a.tar" "$C/manifest.json" "$C/encoder" "$C/world_model" "$D/manifest.json" 2>/dev/null
  tar -cf - "$C/prior" "$C/value" 2>/dev/null | split -b 15m - "$OUT/ckpt_b.tar.part-"; }  # files come back <= 16 MiB
pack
step closed_loop "${CL_S:-110}" python3 -m experiments.closed_loop --ckpt "$C" --env "$ENV" \
  --planners "${PLANNERS:-select,guided}" --episodes "${CL_EPISODES:-100}" --batch "${CL_BATCH:-25}" \
  --candidate-batch "${CAND_BATCH:-16}" --text-table "$T" --out "$OUT/closed_loop_$ENV.json"
step evaluate "${EVAL_S:-45}" python3 -m jvf.evaluate --ckpt "$C" --data "$D" --text-table "$T" \
  --out "$OUT/offline_$ENV.json" --update-manifest
pack
# CA_S > 0: the colour-augmentation A/B of the value (experiments.color_augment) on the frozen stages just trained.
[ "${CA_S:-0}" -gt 0 ] && step color_ab "$CA_S" python3 -m experiments.color_augment --ckpt "$C" --data "$D" \
  --augment "${CA_SHARES:-0,0.5}" --text-table "$T" --work /tmp/color_ab --no-progress --out "$OUT/color_augment_$ENV.json"
step bench "${BENCH_S:-45}" python3 -m experiments.bench_models --ckpt "$C" --iters 5 --out "$OUT/bench_models_gpu.json"
tar -cf "$OUT/logs.tar" -C "$OUT" $(cd "$OUT" && ls -d *.log mcap 2>/dev/null) && rm -rf "$OUT"/*.log "$OUT/mcap"
ls -la "$OUT"
