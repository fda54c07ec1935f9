name: dh_tuning
description: >
  The d_H front of trained checkpoints (Sec. III-C, the feasible set sum_k gamma_c^k c_k <= d_H):
  the cpu preset's three training seeds at 150 000 env steps (the main command's training; d_H
  1.5 in training) each plan with budgets drawn by random search (log-uniform, seeded), 24
  episodes of validation bank 1 at medium density per budget and seed; the best budget maximises
  AER subject to the paper's medium-density SR. dh_tuning_train.yaml trains a model per budget.
success: >
  A best budget exists (some d_H meets SR >= 97.8 % at medium density) and the front shows the
  trade-off: larger d_H, higher AER and AEC.
kind: eval
checkpoints:
  - docs/records/2026-12-24/checkpoints/s0-150k
  - docs/records/2026-12-24/checkpoints/c1-150k
  - docs/records/2026-12-24/checkpoints/c2-150k
search:
  param: planner.cost_budget
  low: 0.1
  high: 5.0
  log: true
  num_samples: 6
  seed: 0
objective:
  metric: AER
  density: medium
  constraint: {metric: SR, op: ">=", value: 97.8, density: medium}
budget:
  eval_episodes: 24
  densities: [medium]
  seed_bank: 1
smoke:
  env: {vehicles_count: 8, duration: 3.0}
  search: {num_samples: 2}
  budget: {eval_episodes: 1}
