# One-GPU job: guided (Ours-B) variants in the closed loop with the shipped checkpoints/<ENV>, held-out paraphrases,
# split train, 2 of 10 actions executed (drawer defaults: the settings of closed_loop_drawer_guided_gpu.json).
# Run on the device from the repo root with TAG and JVF_GIT_REV set; carry [".whl", ".jvf_text"].
#   ENV, K, BATCH   env (default drawer), candidates (default 16) and envs per batch (default 50)
#   SEED            closed-loop seed (default 0)
#   VARIANTS        comma-separated names from the table below (default: all, in that order)
#   EPISODES        episodes per variant (default 100)
#   LIMIT_S         time limit per variant in seconds (default 110)
# Each variant writes $OUT/guided_<ENV>_<name>_seed<SEED>.json (closed_loop saves after every batch) and its log.
#   base     logit guidance, linear ramp alpha(tau) = 0.0005 tau (the default until session 39)
#   lp       guide with log sigmoid(logit) (the write-up's p(u | O=1) ~ p(u) sigmoid(V)^beta), same ramp
#   lp10     the same with ten times the ramp scale (0.005), since (1 - sigmoid(V)) shrinks the pull
#   tr       logit guidance, default ramp, each sample kept within 0.2 of the action bounds of its prior sample
#   lp10tr   lp10 and tr together
ENV=${ENV:-drawer}; K=${K:-16}; BATCH=${BATCH:-50}; SEED=${SEED:-0}; EPISODES=${EPISODES:-100}; LIMIT_S=${LIMIT_S:-110}
VARIANTS=${VARIANTS:-base,lp,lp10,tr,lp10tr}
. experiments/gpu_lib.sh
declare -A FLAGS=(
  [base]="--guide-score logit"
  [lp]="--guide-score log_prob"
  [lp10]="--guide-score log_prob --guidance 0.005"
  [tr]="--guide-score logit --trust-radius 0.2"
  [lp10tr]="--guide-score log_prob --guidance 0.005 --trust-radius 0.2"
)
for v in ${VARIANTS//,/ }; do
  [ -n "${FLAGS[$v]+set}" ] || { echo "[$TAG] unknown variant $v; known: ${!FLAGS[*]}"; exit 2; }
  # shellcheck disable=SC2086  # FLAGS[$v] is a list of options
  step "guided_${ENV}_${v}_seed$SEED" "$LIMIT_S" python3 -m experiments.closed_loop --ckpt "checkpoints/$ENV" \
    --env "$ENV" --planners guided --K "$K" --episodes "$EPISODES" --batch "$BATCH" --candidate-batch 16 \
    --seed "$SEED" --text-table .jvf_text/minilm_table.npz ${FLAGS[$v]} --out "$OUT/guided_${ENV}_${v}_seed$SEED.json"
done
