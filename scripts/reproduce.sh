#!/usr/bin/env bash
# Reproduce every evaluation figure of the README / docs/evaluation.md in one command:
#
#     bash scripts/reproduce.sh [WORK_DIR]        # default WORK_DIR=runs
#
# Stages (each skips what already exists, so an interrupted run continues):
#   1. demos  - scripted-expert demonstrations (64 px) of every task, labelled (adaptive; and the
#               wrench-only baseline on scrape-hard for the IF ablation); SAPIEN flip demos for the
#               cross-simulator row; then one learned vision-only global policy per task
#   2. train  - one local force policy per task on the phi of that task's vision-global policy
#               (+ the wrench-label ablation, + the SAPIEN flip)
#   3. eval   - the tables: methods x tasks, pushed distance, scheduler, IF ablation, contact
#               robustness, generalisation, cross-simulator; held-out seeds from 20000
#   4. report - WORK_DIR/results/report.md and plots
# Trial counts: 20 per Table II row (issue 12), 10 for the stand-in and robustness rows, 5 per
# unseen object. On 2 CPU cores the whole run takes about a day (a policy's training 15-35 min,
# a trial 10-60 s of wall time).
set -euo pipefail
W=${1:-runs}
FP=${FP_ADAPTER:-fp-adapter}
WORKERS=${WORKERS:-2}
mkdir -p "$W/demos" "$W/ck" "$W/results"
R="$W/results"

demos() {  # name task backend episodes seed
  local d="$W/demos/$1"
  if [ ! -f "$d/.labelled" ]; then
    [ -d "$d" ] && [ -n "$(ls "$d" 2>/dev/null)" ] || \
      $FP collect --task "$2" --backend "$3" --episodes "$4" --seed "$5" --workers "$WORKERS" \
        --image-size 64 --out "$d"
    $FP label "$d" && touch "$d/.labelled"
  fi
}
train() {  # name demos labels epochs [train options...]
  local name=$1 demos=$2 labels=$3 epochs=$4
  shift 4
  [ -f "$W/ck/$name/config.json" ] && [ -f "$W/ck/$name/.done" ] && return 0
  $FP train "$W/demos/$demos" --out "$W/ck/$name" --labels "$labels" --epochs "$epochs" \
    --threads 2 "$@" && touch "$W/ck/$name/.done"
}
VISION=(--global-policy plugins/vision_global.py)  # phi of the frozen vision-global policy
# Injected latencies make the tables independent of the machine's speed and load: 0.1 s for a
# global inference (a diffusion policy on a GPU), 5 ms for the local policy (its p95 on 2 CPU
# threads is ~3 ms: `fp-adapter bench local-policy`).
ev() {  # eval arguments...
  $FP eval --workers "$WORKERS" --out "$R" --latency 0.1 --local-latency 0.005 --overwrite "$@"
}

# 1. demonstrations (demo seeds below 10000; validation 10000-19999; evaluations use 20000+)
demos push-and-flip push-and-flip pybullet 50 500
demos flip64 push-and-flip pybullet 40 1000          # the flip vision-global policy's demos
demos plug plug pybullet 50 2000
demos scrape-easy scrape-easy pybullet 50 3000
demos scrape-hard scrape-hard pybullet 50 4000
[ -f "$W/demos/scrape-hard/.wrench" ] || { $FP label "$W/demos/scrape-hard" --method wrench && \
  touch "$W/demos/scrape-hard/.wrench"; }
demos push-and-flip-sapien push-and-flip sapien 30 600

# 1b. the learned vision-only global policy of every task (= plugins/checkpoints/vision_global_*)
tglobal() {  # task demos epochs [camera]
  [ -f "$W/ck/vision-$1/config.json" ] || \
    $FP train-global "$W/demos/$2" --out "$W/ck/vision-$1" --epochs "$3" --threads 2 \
      --camera "${4:-global}"
}
tglobal push-and-flip flip64 30
tglobal plug plug 15
tglobal scrape-easy scrape-easy 12 global+wrist   # the wrist view resolves the face's height
tglobal scrape-hard scrape-hard 12 global+wrist

# 2. local force policies, each on the phi of its task's vision-global policy
# (= plugins/checkpoints/local_force_<task>), and the ablations
vis() { echo --global-policy plugins/vision_global.py --global-option "checkpoint=$W/ck/vision-$1"; }
train flip push-and-flip adaptive 8                    # derived phi
# shellcheck disable=SC2046
train flip-vision push-and-flip adaptive 6 $(vis push-and-flip)
# shellcheck disable=SC2046
train plug plug adaptive 6 $(vis plug)
# shellcheck disable=SC2046
train scrape-easy scrape-easy adaptive 5 $(vis scrape-easy)
# shellcheck disable=SC2046
train scrape-hard scrape-hard adaptive 5 $(vis scrape-hard)
# shellcheck disable=SC2046
train scrape-hard-wrench scrape-hard wrench 5 $(vis scrape-hard)
# shellcheck disable=SC2046
train flip-sapien push-and-flip-sapien adaptive 6 $(vis push-and-flip)

# 3. evaluations
# Table II / final-stage CI / pushed distance / scheduler table: on every task the learned
# vision-only global policy alone (sequential, and through the scheduler) and with its local
# force policy (the default contact-gated router; `--router paper` is the paper's mask-only one);
# the privileged scripted stand-in is a secondary reference row.
vg() { echo --policy vision-global --option "checkpoint=$W/ck/vision-$1"; }
ck() { case $1 in push-and-flip) echo flip-vision ;; *) echo "$1" ;; esac; }
for t in push-and-flip plug scrape-easy scrape-hard; do
  for m in global global+scheduler; do
    # shellcheck disable=SC2046
    ev --task "$t" $(vg "$t") --method "$m" --trials 20
    ev --task "$t" --policy scripted-privileged --method "$m" --trials 10
  done
  # shellcheck disable=SC2046
  ev --task "$t" $(vg "$t") --local "$W/ck/$(ck "$t")" --trials 20 --demos "$W/demos/$t"
  # shellcheck disable=SC2046
  ev --task "$t" $(vg "$t") --local "$W/ck/$(ck "$t")" --trials 20 --router paper
done
# shellcheck disable=SC2046
ev --task flip $(vg push-and-flip) --local "$W/ck/flip" --trials 20 --demos "$W/demos/push-and-flip"
# IF-recovery ablation: wrench-only labels
# shellcheck disable=SC2046
ev --task scrape-hard $(vg scrape-hard) --local "$W/ck/scrape-hard-wrench" --trials 20
# contact robustness: a 20 N sideways push on the forearm 0.5 s after contact, for 0.5 s
ev --task flip $(vg push-and-flip) --method global+scheduler --trials 10 --push 0,20,0 \
  --demos "$W/demos/push-and-flip"
ev --task flip $(vg push-and-flip) --local "$W/ck/flip-vision" --trials 10 --push 0,20,0 \
  --demos "$W/demos/push-and-flip"
# generalisation: unseen objects, 5 trials each
for v in cylinder large small heavy light soft stiff blue; do
  ev --task flip $(vg push-and-flip) --local "$W/ck/flip-vision" --trials 5 --variant "$v"
  ev --task flip $(vg push-and-flip) --method global+scheduler --trials 5 --variant "$v"
done
# cross-simulator: PyBullet-trained on SAPIEN and SAPIEN-trained on PyBullet
ev --task flip --backend sapien $(vg push-and-flip) --local "$W/ck/flip-vision" --trials 10
ev --task flip --backend pybullet $(vg push-and-flip) --local "$W/ck/flip-sapien" --trials 10
ev --task flip --backend sapien $(vg push-and-flip) --local "$W/ck/flip-sapien" --trials 10

# 4. report
$FP report "$R"
