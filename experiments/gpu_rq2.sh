# One-GPU job for RQ2 (flow-prior candidates against CEM at equal compute) and the write-up's baselines: closed loops
# of ENV with the checkpoints in CKPT, held-out paraphrases, split train, 2 of 10 actions executed, batches of BATCH,
# the same seed (so the same scenes and instructions) for every run. Run on the device from the repo root with TAG
# and JVF_GIT_REV set; carry [".whl", ".jvf_text"].
#   ENV        the env (default drawer)
#   CKPT       the checkpoint directory (default checkpoints/ENV; B2 and B3 need its align/ and policy/, which
#              experiments/gpu_baselines.sh trains for the envs that ship without them)
#   BATCH      episodes per batch (default 50)
#   BUDGETS    world-model rollouts per plan, comma-separated, from the table below (default 64,176,704)
#   SEED       closed-loop seed (default 1; guided K = 16 and K = 64 have complete H100 runs at seeds 1 and 2)
#   EPISODES   episodes per run (default 100)
#   LIMIT_S    time limit per run in seconds (default 110; a first batch of 50 with a cold cache needs about 100)
#   CEM_SCALES CEM variants, comma-separated (default vjepa2,data): "vjepa2" runs as cem_<budget>, "data" (CEM at the
#              training data's action std and bounds, --cem-scale data) as cemdata_<budget>
#   B1         1: also run baseline B1, V-JEPA 2-AC's image-goal CEM (--planners cem-image, goal images from the scripted
#              expert), as cemimage_<budget> with CEM's population and iterations, and as cemimagedata_<budget> where
#              CEM_SCALES has "data" (default 0)
#   B2         1: also run baseline B2, language aligned to the latent then B1's CEM (--planners cem-lang; needs
#              CKPT/align, make train-align), as cemlang_<budget> / cemlangdata_<budget> (default 0)
#   CEM_GUARD  a penalty > 0: also run CEM on the value with the exploitation guard --disagreement-penalty CEM_GUARD
#              (every sample's score minus it times the value ensemble's disagreement), at each of CEM_SCALES, as
#              cemguard_<budget> / cemguarddata_<budget> (default: not run)
#   SELIMG     1: also run select ranked by B1's image energy (--objective image, the expert's goal images) with
#              K = budget, as selectimage_<budget>: B1's objective with the flow prior's candidates (default 0)
#   B3         1: also run baseline B3, the language-conditioned flow policy (--planners bc; needs
#              CKPT/policy, make train-policy), once, as bc (it ranks no candidates) (default 0)
#   SKIP       run names to leave out, space-separated (e.g. "select_176 cem_176", which session 40 ran)
# Each budget runs select with K = budget and CEM (V-JEPA 2-AC's scheme, jvf.planners.cem defaults) with
# K x iterations = budget. Guided with K candidates and 10 flow steps costs 11 K rollouts: 176 is guided K = 16 and
# 704 is guided K = 64 (experiments/gpu_guided_sweep.sh). JSONs: $OUT/rq2_<ENV>_<run>_<budget>_seed<SEED>.json,
# saved after every batch; all output goes to one log, $OUT/rq2_<ENV>_seed<SEED>.log (a call returns 8 files).
BUDGETS=${BUDGETS:-64,176,704}; SEED=${SEED:-1}; EPISODES=${EPISODES:-100}; LIMIT_S=${LIMIT_S:-110}
CEM_SCALES=${CEM_SCALES:-vjepa2,data}; SKIP=${SKIP:-}; B1=${B1:-0}; B2=${B2:-0}; B3=${B3:-0}; SELIMG=${SELIMG:-0}
CEM_GUARD=${CEM_GUARD:-}; ENV=${ENV:-drawer}; CKPT=${CKPT:-checkpoints/$ENV}; BATCH=${BATCH:-50}
. experiments/gpu_lib.sh
declare -A CEM=([64]="16 4" [176]="16 11" [704]="64 11")  # budget -> CEM population K, iterations
LOG="$OUT/rq2_${ENV}_seed$SEED.log"
run() { local name=$1 t0=$SECONDS rc; shift
  case " $SKIP " in *" $name "*) echo "[$TAG] $name skipped"; return;; esac
  echo "=== $name: $*" >> "$LOG"
  timeout "$LIMIT_S" python3 -m experiments.closed_loop --ckpt "$CKPT" --env "$ENV" --episodes "$EPISODES" \
    --batch "$BATCH" --seed "$SEED" --text-table .jvf_text/minilm_table.npz \
    --out "$OUT/rq2_${ENV}_${name}_seed$SEED.json" \
    "$@" >> "$LOG" 2>&1; rc=$?
  echo "[$TAG] $name rc=$rc $((SECONDS - t0))s"; grep "^\[jvf\] [a-z-]*: [0-9]*/" "$LOG" | tail -1; }
for b in ${BUDGETS//,/ }; do
  [ -n "${CEM[$b]+set}" ] || { echo "[$TAG] unknown budget $b; known: ${!CEM[*]}"; exit 2; }
  read -r ck ci <<< "${CEM[$b]}"
  run "select_$b" --planners select --K "$b"
  for sc in ${CEM_SCALES//,/ }; do
    case $sc in vjepa2) x=;; data) x=data;; *) echo "[$TAG] unknown CEM scale $sc; known: vjepa2, data"; exit 2;; esac
    run "cem${x}_$b" --planners cem --K "$ck" --cem-iterations "$ci" --cem-scale "$sc"
    [ -n "$CEM_GUARD" ] && run "cemguard${x}_$b" --planners cem --K "$ck" --cem-iterations "$ci" --cem-scale "$sc" \
      --disagreement-penalty "$CEM_GUARD"
    [ "$B1" = 1 ] && run "cemimage${x}_$b" --planners cem-image --K "$ck" --cem-iterations "$ci" --cem-scale "$sc"
    [ "$B2" = 1 ] && run "cemlang${x}_$b" --planners cem-lang --K "$ck" --cem-iterations "$ci" --cem-scale "$sc"
  done
  [ "$SELIMG" = 1 ] && run "selectimage_$b" --planners select --K "$b" --objective image
done
[ "$B3" = 1 ] && run bc --planners bc
