#!/usr/bin/env bash
# One-GPU benchmark job (no training): expert success over 256 episodes per task, env throughput at B=1024/4096,
# and the model/planner benchmarks at the default config's sizes (random weights; timing does not depend on them).
# Usage (GPU machine, repo root, $OUT collects results): bash experiments/gpu_bench.sh
# Before the first call: ../shared/tools/device-wheels.sh && python -m experiments.slim_device_wheels (fits 64 MiB).
# Pass JVF_GIT_REV=<the local HEAD> in the run command: the device's copy of .git may be stale, and every JSON,
# manifest and log records that revision.
set -u
TAG=gpu_bench
. experiments/gpu_lib.sh
step models "${MODELS_S:-100}" python3 -m experiments.bench_models --iters 5 --out "$OUT/bench_models_gpu.json"
step expert "${EXPERT_S:-130}" python3 -m experiments.expert_eval --episodes 256 --configs nominal --out "$OUT/expert_success_gpu.json"
step env "${ENV_S:-110}" python3 -m experiments.bench_env --batches 1024,4096 --steps 20 --out "$OUT/bench_env_gpu.json"
tar -cf "$OUT/logs.tar" -C "$OUT" $(cd "$OUT" && ls *.log) && rm -f "$OUT"/*.log
ls -la "$OUT"
