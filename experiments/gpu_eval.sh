#!/usr/bin/env bash
# One-GPU evaluation job for the shipped checkpoints (no training). In this order: DATA_S > 0 times
# `make data ENV=drawer EPISODES=2000` (64x64) and benchmarks its loader; ENV_S > 0 the env throughput at B = 4096;
# PLAN_S > 0 the planner latency table at K = 16, 64, 256; SCALE_S > 0 the world-model train step's MFU at wider
# predictors; then closed-loop success with held-out paraphrases on split train for each env of ENVS (default
# "drawer pick"; ENVS= skips it), planners PLANNERS (select and guided), CL_EPISODES (100) each.
# Each step has its own time limit and writes its JSON as it goes.
# Usage (GPU machine, repo root, $OUT collects results): ENVS="drawer pick" bash experiments/gpu_eval.sh
# Before the first call: ../shared/tools/device-wheels.sh && python -m experiments.slim_device_wheels (fits 64 MiB).
# Pass JVF_GIT_REV=<the local HEAD> in the run command: the device's copy of .git may be stale, and every JSON,
# manifest and log records that revision.
set -u
TAG=gpu_eval
. experiments/gpu_lib.sh
T=.jvf_text/minilm_table.npz
# What `make data ENV=drawer EPISODES=2000` runs (64x64), timed, then the loader benchmark of `make bench-data`.
[ "${DATA_S:-0}" -gt 0 ] && step data "$DATA_S" python3 -m jvf.data generate --env drawer --episodes 2000 \
  --out /tmp/data/drawer2000 --image-size 64 --no-progress && \
  step bench_data 40 python3 -m jvf.data bench /tmp/data/drawer2000 --out "$OUT/bench_data_gpu.json"
[ "${ENV_S:-0}" -gt 0 ] && step env "$ENV_S" python3 -m experiments.bench_env --batches 4096 --steps 20 \
  --out "$OUT/bench_env_gpu_4096.json"
[ "${PLAN_S:-0}" -gt 0 ] && step plan "$PLAN_S" python3 -m experiments.bench_models --what plan --Ks 16,64,256 --iters 5 \
  --out "$OUT/bench_models_gpu_plan_k256.json"
[ "${SCALE_S:-0}" -gt 0 ] && step wm_scale "$SCALE_S" python3 -m experiments.bench_models --what wm_scale --iters 5 \
  --out "$OUT/bench_models_gpu_wm_scale.json"
for ENV in ${ENVS-drawer pick}; do
  step "cl_$ENV" "${CL_S:-150}" python3 -m experiments.closed_loop --ckpt "${CKPT_ROOT:-checkpoints}/$ENV" --env "$ENV" \
    --planners "${PLANNERS:-select,guided}" --episodes "${CL_EPISODES:-100}" --batch "${CL_BATCH:-50}" \
    --candidate-batch "${CAND_BATCH:-16}" --text-table "$T" --out "$OUT/closed_loop_${ENV}_gpu.json"
done
tar -cf "$OUT/logs.tar" -C "$OUT" $(cd "$OUT" && ls *.log) && rm -f "$OUT"/*.log
ls -la "$OUT"
