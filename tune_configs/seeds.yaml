name: seeds
description: >
  Five training seeds of the full WM-RMoE method (paper Sec. V-A: all algorithms trained over
  3e5 steps with five seeds), each evaluated at low / medium / high density.
success: >
  Paper Table I: SR 100 / 97.8 / 91.6 % and AEC 8.2 / 11.3 / 17.8 at low / medium / high, with
  a seed-to-seed std of SR of at most 3.5 points. Our reward and cost are our own (docs/ENVIRONMENT.md),
  so AER and AEC are compared with IDM-MOBIL in the same harness, not with the paper's numbers.
preset: cpu
grid:
  training.seed: [0, 1, 2, 3, 4]
budget:
  stop_env_steps: 300000
  eval_episodes: 100
  densities: [low, medium, high]
  checkpoint_every: 20
criteria:
  - {metric: SR, op: ">=", value: 97.8, density: medium}
  - {metric: SR, op: ">=", value: 91.6, density: high}
smoke:
  preset: debug
  env: {vehicles_count: 8, duration: 3.0}
  grid:
    training.seed: [0, 1]
  budget: {stop_env_steps: 60, eval_episodes: 2, densities: [medium], checkpoint_every: 2}
  runners: {rollout_fragment_length: 20}
