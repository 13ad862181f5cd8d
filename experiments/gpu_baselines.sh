#!/usr/bin/env bash
# One-GPU job for the write-up's baselines on an env that ships without them (pick, place, stack): train B2's
# language-to-latent aligner (jvf.align) and B3's language-conditioned flow policy (jvf.policy) on the frozen encoder
# of the shipped checkpoints/ENV, with the data those checkpoints were trained on, then run B1, B2, B3 and Ours-A
# closed loops on the same scenes through experiments/gpu_rq2.sh.
# Usage (device, repo root; carry [".whl", ".jvf_text"]; TAG and JVF_GIT_REV set):
#   ENV=pick bash experiments/gpu_baselines.sh
#   ENV          the env (default pick)
#   DATA         a dataset to train on (default: regenerate checkpoints/ENV's, its manifest's data_config, at
#                /tmp/data/ENV; the generator is deterministic given its config, and the trainers print a warning
#                when the digest differs from the manifest's)
#   WORK         where the working checkpoint directory goes (default /tmp/jvf_baselines): WORK/ENV is a copy of
#                checkpoints/ENV's stages and manifest, into which align/ and policy/ are trained
#   ALIGN_STEPS, POLICY_STEPS  training steps (default: jvf.align's and jvf.policy's defaults)
#   DATA_S, ALIGN_S, POLICY_S  the steps' time limits in seconds (default 240, 120, 120; 0 skips the step)
#   UNPACK       a baselines_<ENV>.tar of an earlier call (carried): restores WORK/ENV's align/ and policy/ and so
#                skips the training on a fresh machine
#   RQ2          1 (default): then run experiments/gpu_rq2.sh with CKPT=WORK/ENV and B1=1 B2=1 B3=1; every other
#                gpu_rq2.sh variable (BUDGETS, SKIP, EPISODES, SEED, LIMIT_S, CEM_SCALES, BATCH) passes through;
#                BUDGETS defaults to 176 and CEM_SCALES to vjepa2 here
# A second call on the same warm machine skips what is there (the dataset's manifest, a stage's latest checkpoint).
# $OUT gets baselines_<ENV>.tar (align/ and policy/ with their meta: command, git revision, data digest, held-out
# metrics; a few MB), the steps' logs, gpu_rq2.sh's JSONs and its log. Ship the tar's two folders into checkpoints/ENV.
set -u
ENV=${ENV:-pick}; WORK=${WORK:-/tmp/jvf_baselines}; TAG=${TAG:-gpu_baselines}
. experiments/gpu_lib.sh
SRC=checkpoints/$ENV; C=$WORK/$ENV; T=.jvf_text/minilm_table.npz
[ -f "$SRC/manifest.json" ] || { echo "[$TAG] $SRC/manifest.json is missing: no shipped checkpoints for $ENV"; exit 2; }
mkdir -p "$C"
for stage in manifest.json encoder world_model prior value; do
  [ -e "$C/$stage" ] || cp -r "$SRC/$stage" "$C/" || exit 1
done
if [ -n "${UNPACK:-}" ]; then
  tar -xf "$UNPACK" -C "$C" || { echo "[$TAG] cannot unpack $UNPACK"; exit 1; }
fi
trained() { [ -f "$C/$1/latest" ]; }
if ! { trained align && trained policy; } && [ -z "${DATA:-}" ]; then
  DATA=/tmp/data/$ENV
  if [ ! -f "$DATA/manifest.json" ]; then
    read -r -a GEN <<< "$(python3 -c 'import json, sys
c = json.load(open(sys.argv[1]))["data_config"]
print(" ".join(f"--{k.replace(chr(95), chr(45))} {v}" for k, v in c.items() if v is not None))' "$SRC/manifest.json")"
    step data "${DATA_S:-240}" python3 -m jvf.data generate "${GEN[@]}" --out "$DATA" --no-progress || exit 1
  fi
fi
trained align || step align "${ALIGN_S:-120}" python3 -m jvf.align train --ckpt "$C" --data "$DATA" --text-table "$T" \
  --no-progress ${ALIGN_STEPS:+--steps "$ALIGN_STEPS"}
trained policy || step policy "${POLICY_S:-120}" python3 -m jvf.policy train --ckpt "$C" --data "$DATA" \
  --text-table "$T" --no-progress ${POLICY_STEPS:+--steps "$POLICY_STEPS"}
trained align && trained policy || { echo "[$TAG] align or policy did not finish: no closed loops"; exit 1; }
tar -cf "$OUT/baselines_$ENV.tar" -C "$C" align policy || exit 1
[ "${RQ2:-1}" = 1 ] || exit 0
ENV=$ENV CKPT=$C B1=1 B2=1 B3=1 BUDGETS=${BUDGETS:-176} CEM_SCALES=${CEM_SCALES:-vjepa2} TAG=$TAG \
  bash experiments/gpu_rq2.sh
