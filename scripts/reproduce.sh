#!/usr/bin/env bash
# Reproduce every evaluation figure of the README / docs/evaluation.md in one command:
#
#     bash scripts/reproduce.sh [WORK_DIR]        # default WORK_DIR=runs
#
# Stages (each skips what already exists, so an interrupted run continues):
#   1. demos  - scripted-expert demonstrations (64 px) of every task, labelled (adaptive; and the
#               wrench-only baseline on scrape-hard for the IF ablation); SAPIEN flip demos for the
#               cross-simulator row
#   2. train  - one local force policy per task (+ the wrench-label ablation, + the SAPIEN flip)
#   3. eval   - the tables: methods x tasks, pushed distance, scheduler, IF ablation, contact
#               robustness, generalisation, cross-simulator; held-out seeds from 20000
#   4. report - WORK_DIR/results/report.md and plots
# Trial counts follow the paper (20 flip, 10 others; 5 per unseen object). On 2 CPU cores the
# whole run takes several hours (training ~10 min per policy, a trial 5-15 s of wall time).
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

# 1. demonstrations (seeds below 20000; evaluations use 20000+)
demos push-and-flip push-and-flip pybullet 50 500
demos plug plug pybullet 40 3000
demos scrape-hard scrape-hard pybullet 40 3000
demos scrape-easy scrape-easy pybullet 40 3000
[ -f "$W/demos/scrape-hard/.wrench" ] || { $FP label "$W/demos/scrape-hard" --method wrench && \
  touch "$W/demos/scrape-hard/.wrench"; }
demos push-and-flip-sapien push-and-flip sapien 30 600

# 2. local force policies
train flip push-and-flip adaptive 8                    # derived phi
train flip-vision push-and-flip adaptive 6 "${VISION[@]}"  # = the shipped checkpoint
train scrape-hard scrape-hard adaptive 5
train plug plug adaptive 5
train scrape-easy scrape-easy adaptive 4
train scrape-hard-wrench scrape-hard wrench 5
train flip-sapien push-and-flip-sapien adaptive 6 "${VISION[@]}"

# 3. evaluations
# Table II / final-stage CI / pushed distance / scheduler table (flip: the learned vision-only
# global policy; plug and scrape: the privileged scripted stand-in, the only global policy we ship
# for them)
for m in global global+scheduler; do
  ev --task flip --policy vision-global --method "$m" --trials 20
  ev --task flip --policy scripted-privileged --method "$m" --trials 20
done
ev --task flip --policy vision-global --local "$W/ck/flip-vision" --trials 20 \
  --demos "$W/demos/push-and-flip"
ev --task flip --policy vision-global --local "$W/ck/flip" --trials 20 --demos "$W/demos/push-and-flip"
for t in plug scrape-easy scrape-hard; do
  for m in global global+scheduler; do
    ev --task "$t" --policy scripted-privileged --method "$m" --trials 10
  done
  ev --task "$t" --policy scripted-privileged --local "$W/ck/$t" --trials 10 --demos "$W/demos/$t"
done
# the opt-in router contact gate (not in the paper)
ev --task flip --policy vision-global --local "$W/ck/flip-vision" --trials 20 --contact-gate 1.0 \
  --demos "$W/demos/push-and-flip"
for t in scrape-easy scrape-hard; do
  ev --task "$t" --policy scripted-privileged --local "$W/ck/$t" --trials 10 --contact-gate 1.0 \
    --demos "$W/demos/$t"
done
# IF-recovery ablation: wrench-only labels
ev --task scrape-hard --policy scripted-privileged --local "$W/ck/scrape-hard-wrench" --trials 10
# contact robustness: a 20 N sideways push on the forearm 0.5 s after contact, for 0.5 s
ev --task flip --policy vision-global --method global+scheduler --trials 10 --push 0,20,0 \
  --demos "$W/demos/push-and-flip"
ev --task flip --policy vision-global --local "$W/ck/flip-vision" --trials 10 --push 0,20,0 \
  --demos "$W/demos/push-and-flip"
# generalisation: unseen objects, 5 trials each
for v in cylinder large small heavy light soft stiff blue; do
  ev --task flip --policy vision-global --local "$W/ck/flip-vision" --trials 5 --variant "$v"
  ev --task flip --policy vision-global --method global+scheduler --trials 5 --variant "$v"
done
# cross-simulator: PyBullet-trained on SAPIEN and SAPIEN-trained on PyBullet
ev --task flip --backend sapien --policy vision-global --local "$W/ck/flip-vision" --trials 10
ev --task flip --backend pybullet --policy vision-global --local "$W/ck/flip-sapien" --trials 10
ev --task flip --backend sapien --policy vision-global --local "$W/ck/flip-sapien" --trials 10

# 4. report
$FP report "$R"
