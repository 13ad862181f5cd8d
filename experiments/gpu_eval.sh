#!/usr/bin/env bash
# One-GPU evaluation job for the shipped checkpoints (no training). In this order: DATA_S > 0 times
# `make data ENV=drawer EPISODES=2000` (64x64) and benchmarks its loader; ENV_S > 0 the env throughput at the batch
# sizes ENV_BATCHES (default 4096, comma-separated) in modes ENV_MODES;
# PLAN_S > 0 the planner latency table at K = 16, 64, 256; SCALE_S > 0 the world-model train step's MFU at wider
# predictors (SCALE_WIDTHS, SCALE_BATCH; SCALE_ATTENTION: comma list of nn.ATTENTION_IMPLS, one arm each); then
# closed-loop success with held-out paraphrases on split train for each env of ENVS (default "drawer pick"; ENVS=
# skips it), planners PLANNERS (default "select guided"), CL_EPISODES (100) each.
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
[ "${ENV_S:-0}" -gt 0 ] && step env "$ENV_S" python3 -m experiments.bench_env --batches "${ENV_BATCHES:-4096}" \
  --steps 20 --modes "${ENV_MODES:-state,render,render_only}" --out "$OUT/bench_env_gpu_$(echo "${ENV_BATCHES:-4096}" | tr , _).json"
[ "${PLAN_S:-0}" -gt 0 ] && step plan "$PLAN_S" python3 -m experiments.bench_models --what plan --Ks 16,64,256 --iters 5 \
  --out "$OUT/bench_models_gpu_plan_k256.json"
[ "${SCALE_S:-0}" -gt 0 ] && step wm_scale "$SCALE_S" python3 -m experiments.bench_models --what wm_scale --iters 5 \
  --scale-widths "${SCALE_WIDTHS:-192,512,1024}" --scale-batch "${SCALE_BATCH:-256}" \
  --scale-attention "${SCALE_ATTENTION:-einsum}" --out "$OUT/bench_models_gpu_wm_scale.json"
# One step per env and planner, each with its own K (CL_K_select, CL_K_guided; default 64) and time limit
# (CL_S_select, CL_S_guided; default CL_S). Later steps of the same program hit the compilation cache: every env and
# checkpoint of one config shares one MPC program per planner.
for ENV in ${ENVS-drawer pick}; do
  for P in ${PLANNERS:-select guided}; do
    kv=CL_K_$P; sv=CL_S_$P
    step "cl_${ENV}_$P" "${!sv:-${CL_S:-150}}" python3 -m experiments.closed_loop --ckpt "${CKPT_ROOT:-checkpoints}/$ENV" \
      --env "$ENV" --planners "$P" --K "${!kv:-64}" --episodes "${CL_EPISODES:-100}" --batch "${CL_BATCH:-50}" \
      --candidate-batch "${CAND_BATCH:-16}" --text-table "$T" --out "$OUT/closed_loop_${ENV}_${P}_gpu.json"
  done
done
tar -cf "$OUT/logs.tar" -C "$OUT" $(cd "$OUT" && ls *.log) && rm -f "$OUT"/*.log
ls -la "$OUT"
