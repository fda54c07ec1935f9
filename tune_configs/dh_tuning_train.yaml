name: dh_tuning_train
description: >
  Tune the trajectory-level cost budget d_H of GMM-CCEM (Sec. III-C, the feasible set
  sum_k gamma_c^k c_k <= d_H) by random search in training: each sampled d_H trains its own
  model, which plans with it from the planner's start; AER is maximised subject to a success-rate
  constraint on validation bank 1, and the safety/efficiency front (AER up, AEC down) reported.
  dh_tuning.yaml is the cheaper front of already trained checkpoints.
success: >
  A best cell exists (some d_H meets SR >= 97.8 % at medium density) and the front shows the
  trade-off: larger d_H, higher AER and AEC.
preset: cpu
search:
  param: planner.cost_budget
  low: 0.05
  high: 5.0
  log: true
  num_samples: 8
  seed: 0
objective:
  metric: AER
  density: medium
  constraint: {metric: SR, op: ">=", value: 97.8, density: medium}
budget:
  stop_env_steps: 100000
  eval_episodes: 100
  densities: [medium]
  seed_bank: 1
  checkpoint_every: 20
smoke:
  preset: debug
  env: {vehicles_count: 8, duration: 3.0}
  search: {num_samples: 2}
  budget: {stop_env_steps: 40, eval_episodes: 1, densities: [medium], checkpoint_every: 2}
  runners: {rollout_fragment_length: 20}
