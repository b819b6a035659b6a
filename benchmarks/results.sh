#!/usr/bin/env bash
# Regenerates every table of docs/RESULTS.md through the served path (ride eval runs Runtime.step;
# method ride is the served depth). Run from the repository root:
#   benchmarks/results.sh [OUT_DIR]        then   .venv/bin/python benchmarks/results_tables.py docs/results
# Needs ../shared (icl_livingroom1), the ICL map and the synthetic test worlds, made once with
#   .venv/bin/ride map build ../shared/data/icl_livingroom1 --every 10 --out runs/icl_every10.ply
#   for s in 1 9 15; do .venv/bin/ride synth --seed $s --out runs/test_seeds/seed_$s --frames 60 --quiet; done
# TABLES picks a subset, e.g. TABLES="1 8" (default: all, in this order).
set -euo pipefail
OUT=${1:-docs/results}
CKPT=models/checkpoints/ride_calibrator.pt
ICL=../shared/data/icl_livingroom1
ABL=ride,ride_torch,ride_no_state,robust_scale_spatial,ride_shuffled_history,ride_shuffled_flow,ride_no_flow_conf
mkdir -p "$OUT"
# world name → "SEQ MAP EVERY OUTAGE_START"
declare -A W=([icl]="$ICL runs/icl_every10.ply 2 100" [synth1]="runs/test_seeds/seed_1 runs/test_seeds/seed_1/map.ply 1 30"
              [synth9]="runs/test_seeds/seed_9 runs/test_seeds/seed_9/map.ply 1 30"
              [synth15]="runs/test_seeds/seed_15 runs/test_seeds/seed_15/map.ply 1 30")
# Part 1 relocalizes every frame (the paper's schedule) at the serving render scale 0.6; the
# realtime preset's own numbers (pose tracked between relocalizations) are docs/RESULTS.md "Presets".
# PIPE replaces these arguments, e.g. PIPE="--preset realtime" for every table under the default.
read -r -a PIPE_ARGS <<< "${PIPE---preset paper --set pipeline.localizer.render_scale=0.6}"
run() { echo "results: $* ${PIPE_ARGS[*]}" >&2; .venv/bin/ride eval "$@" "${PIPE_ARGS[@]}" --quiet; }
for t in ${TABLES:-1 8 1b 3 4 2}; do
  for w in icl synth1 synth9 synth15; do
    read -r seq map every out0 <<< "${W[$w]}"
    case $t in
      # Table 1: the default configuration (packaged FastDepth, one pass), uninterrupted routes
      1) for m in rgbd reloc; do run "$seq" --map "$map" --anchors $m --every $every --json "$OUT/t1_${w}_$m.json"; done ;;
      # Table 1b: the same with a 10-frame anchor outage
      1b) for m in rgbd reloc; do run "$seq" --map "$map" --anchors $m --every $every --outage $out0 10 \
            --json "$OUT/t1b_${w}_$m.json"; done ;;
      # Table 2: ablations (the torch twin of the served calibrator on the served step's inputs)
      2) for m in rgbd reloc; do run "$seq" --map "$map" --anchors $m --every $every --checkpoint "$CKPT" \
           --methods "$ABL" --json "$OUT/t2_${w}_$m.json"; done ;;
      # Table 3: other priors (the calibrator is trained on all three), rgbd anchors, synthetic worlds
      3) [ "$w" = icl ] || for p in map simulated:7; do run "$seq" --map "$map" --prior $p --anchors rgbd \
           --every $every --json "$OUT/t3_${w}_${p%%:*}.json"; done ;;
      # Table 4: ICL, reloc anchors, the simulated prior in place of FastDepth
      4) [ "$w" != icl ] || run "$seq" --map "$map" --prior simulated:7 --anchors reloc --every $every \
           --json "$OUT/t4_${w}_reloc.json" ;;
      # Table 8: the quality configuration (flip + multiscale prior, second-pass relocalization)
      8) run "$seq" --map "$map" --prior 'fastdepth#flip,multiscale' --second-pass --anchors reloc --every $every \
           --json "$OUT/t8_${w}_reloc.json" ;;
    esac
  done
done
