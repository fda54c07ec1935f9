name: horizon
description: >
  The paper's horizon ablation (Sec. V-C, Fig. "Learning dynamics under different planning
  horizons"): the GMM-CCEM planning horizon H in {5, 10, 15, 20}, two training seeds each at the
  main command's budget and runners (110 000 env steps, 2 runners x 4 envs; the paper trains 3e5
  steps: --spec-set budget.stop_env_steps=300000), 100 episodes of the test bank at medium density.
success: >
  Paper: H = 15 reaches the highest reward and a success rate near 1.0; H = 5 and 10 plateau
  early; H = 20 oscillates. Check: the H = 15 cell has the highest AER at medium density and an
  SR of at least 95 %.
preset: cpu
reference: "planner.horizon=15"  # every other cell minus this one, paired by training seed and episode
grid:
  planner.horizon: [5, 10, 15, 20]
  training.seed: [0, 1]
runners: {num_env_runners: 2, num_envs_per_runner: 4}
budget:
  stop_env_steps: 110000
  eval_episodes: 100
  densities: [medium]
  checkpoint_every: 20
criteria:
  - {metric: SR, op: ">=", value: 95.0, density: medium, cell: "planner.horizon=15"}
smoke:
  preset: debug
  reference: "planner.horizon=4"
  env: {vehicles_count: 8, duration: 3.0}
  grid:
    planner.horizon: [2, 4]
    training.seed: [0]
  budget: {stop_env_steps: 60, eval_episodes: 2, densities: [medium], checkpoint_every: 2}
  runners: {num_env_runners: 1, num_envs_per_runner: 1, rollout_fragment_length: 20}
