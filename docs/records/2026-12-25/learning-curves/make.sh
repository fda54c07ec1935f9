#!/bin/bash
# Rebuilds curves.md and curves.png here from the training rows kept in docs/records (no Ray):
# WM-RMoE's cpu preset at d_H 0.23 (the preset's since 2026-12-25), seeds 0 and 1, and at the
# former 1.5, seeds 0 (the main command's run then), 1 and 2; SafeDreamer seeds 0 and 1;
# DreamerV3 seed 0; SAC seed 0;
# every run compared at the main command's 110 000 env steps.
set -e
cd "$(dirname "$0")/../../../.."
R=docs/records
wmrmoe report curves \
  "WM-RMoE cpu=$R/2026-12-25/dh023/dh023-0+$R/2026-12-25/dh023/dh023-1" \
  "WM-RMoE cpu, d_H 1.5=$R/2026-12-24/main+$R/2026-12-24/c1+$R/2026-12-24/c2" \
  "SafeDreamer (OSRP-Lag)=$R/2026-12-24/baselines/sd-0+$R/2026-12-25/baselines/sd-1" \
  "DreamerV3 (RLlib)=$R/2026-12-25/baselines/dreamerv3-0" \
  "SAC (RLlib)=$R/2026-12-25/baselines/sac-0" \
  --bin-steps 10000 --max-env-steps 110000 \
  --out $R/2026-12-25/learning-curves/curves.md --plot $R/2026-12-25/learning-curves/curves.png
