#!/usr/bin/env bash
# One-GPU job for issue 4's H = 10 target: does a residual world model with a long rollout loss, trained longer on
# ~2,000 scenes, reach world-model / copy-last L1 <= 0.5 (it did: 0.429)? In one device call:
#   data (EPISODES pick episodes, MJX) -> encoder + direct world model (jvf.pipeline, config CONFIG)
#   -> jvf.evaluate --what wm,probe: the direct arm's H = 1, 5, 10 and the linear probes (trained vs random encoder)
#      with ~10x the scenes of the CPU runs
#   -> experiments.wm_residual: residual arms for each rollout-loss length in WM_KS, WM_STEPS steps each,
#      all arms scored against copy-last at H = 1..10 on the held-out episodes (scenes no stage saw).
# Usage (GPU machine, repo root; $OUT collects what comes back):
#   JVF_GIT_REV=<local HEAD> [EPISODES=2048 CONFIG=small WM_KS=10 WM_STEPS=8000] bash experiments/gpu_wm.sh
# The defaults are the run that met the target on one H100 (H = 10 ratio 0.429; experiments/results/
# gpu_h100_2026-12-21.md, call 2): 370.9 s in all there, inside one 600 s device call.
# Before the first call: ../shared/tools/device-wheels.sh && python -m experiments.slim_device_wheels (fits 64 MiB).
set -u
ENV=${ENV:-pick}; EPISODES=${EPISODES:-2048}; TAG=gpu_wm
. experiments/gpu_lib.sh
T=.jvf_text/minilm_table.npz; D=/tmp/data/$ENV; C=/tmp/gpu_wm/$ENV
step data "${DATA_S:-170}" python3 -m jvf.data generate --env "$ENV" --episodes "$EPISODES" --batch "${BATCH:-256}" \
  --shard-episodes 256 --out "$D" --no-progress
step train "${TRAIN_S:-90}" python3 -m jvf.pipeline --env "$ENV" --data "$D" --out "$C" --config "${CONFIG:-small}" \
  --stages encoder,world_model --text-table "$T" --no-progress --wm-steps "${DIRECT_STEPS:-2000}"
step evaluate "${EVAL_S:-50}" python3 -m jvf.evaluate --ckpt "$C" --data "$D" --what wm,probe --text-table "$T" \
  --out "$OUT/offline_wm_probe_${ENV}_gpu.json"
step wm_residual "${WM_S:-270}" python3 -m experiments.wm_residual --ckpt "$C" --data "$D" --work /tmp/gpu_wm/work \
  --text-table "$T" --rollout-steps "${WM_KS:-10}" --wm-steps "${WM_STEPS:-8000}" --out "$OUT/wm_residual_${ENV}_gpu.json"
cp "$C/manifest.json" "$OUT/wm_ckpt_manifest.json" 2>/dev/null
tar -cf "$OUT/logs.tar" -C "$OUT" $(cd "$OUT" && ls *.log) && rm -f "$OUT"/*.log
ls -la "$OUT"
