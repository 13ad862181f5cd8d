#!/usr/bin/env bash
# One-GPU run of experiments.candidate_value on the shipped pick checkpoint, then closed loops (select, K = 64,
# held-out paraphrases, split train, 100 episodes per seed) of the fine-tuned value over SEEDS (default 0 1), and of the shipped
# value over BASE_SEEDS (a baseline on the same card; default 1, empty for none). The fine-tuned value stage is packed into $OUT.
# Usage (GPU machine, repo root): JVF_GIT_REV=<HEAD> bash experiments/gpu_candidate_value.sh
#   SCENES, TEST_SCENES, STARTS, ROUNDS, STEPS, BATCH, EXTRA (more candidate_value flags, e.g. "--real
#   --instr-weight 1" for the instruction pairs); CV_S, CL_S (step limits). With a cold compilation cache allow CV_S of
#   about 540 s (calls 1 and 2 of gpu_h100_2026-12-22_session36.md) and about 200 s for the first closed loop.
# Before the first call: ../shared/tools/device-wheels.sh && python -m experiments.slim_device_wheels (fits 64 MiB).
set -u
TAG=gpu_candidate_value
. experiments/gpu_lib.sh
T=.jvf_text/minilm_table.npz; W=/tmp/candidate_value
rm -rf "$W"  # a warm machine may hold an earlier call's value; the closed loops must only ever run this call's
step candidate_value "${CV_S:-330}" python3 -m experiments.candidate_value --ckpt checkpoints/pick \
  --scenes "${SCENES:-256}" --test-scenes "${TEST_SCENES:-64}" --starts "${STARTS:-0,3,6,9,12}" \
  --rounds "${ROUNDS:-2}" --K 16 --chunk 128 --steps "${STEPS:-3000}" --batch "${BATCH:-64}" ${EXTRA:-} \
  --text-table "$T" --work "$W" --out "$OUT/candidate_value_pick_gpu.json"
for s in ${SEEDS-0 1}; do [ -f "$W/value/latest" ] && step "cl_cv_seed$s" "${CL_S:-100}" python3 -m experiments.closed_loop \
  --ckpt "$W/agent/pick" --env pick --planners select --episodes 100 --batch 50 --candidate-batch 16 --seed "$s" \
  --text-table "$T" --out "$OUT/closed_loop_pick_candidate_value_seed${s}_gpu.json"; done
for s in ${BASE_SEEDS-1}; do step "cl_shipped_seed$s" "${CL_S:-100}" python3 -m experiments.closed_loop \
  --ckpt checkpoints/pick --env pick --planners select --episodes 100 --batch 50 --candidate-batch 16 --seed "$s" \
  --text-table "$T" --out "$OUT/closed_loop_pick_shipped_seed${s}_gpu.json"; done
tar -cf "$OUT/value_candidate.tar" -C "$W" value agent/pick/manifest.json 2>/dev/null
tar -cf "$OUT/logs.tar" -C "$OUT" $(cd "$OUT" && ls -d *.log 2>/dev/null) && rm -f "$OUT"/*.log
ls -la "$OUT"
