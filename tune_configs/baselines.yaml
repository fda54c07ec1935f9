name: baselines
description: >
  The paper's Table II comparison in one harness: WM-RMoE and the baselines (safedreamer, dreamerv3,
  sac, sac-lag, cvpo; `wmrmoe train --algo`), three training seeds each at the main command's step budget (110 000 env
  steps, 2 env runners x 4 envs), each final checkpoint evaluated on 100 episodes per density of
  the test bank. IDM-MOBIL needs no training: `wmrmoe eval --policy idm-mobil` on the same seeds.
success: >
  Paper Table II at medium density: WM-RMoE SR 97.8 %, SAC-Lag below it, SAC the highest AER with a
  much lower SR. Check: WM-RMoE >= every baseline in SR at medium density.
preset: cpu
runners: {num_env_runners: 2, num_envs_per_runner: 4, rollout_fragment_length: 50}
# trials run one seed of every algo at a time (Tune varies the first key, algo, fastest); the
# RLlib baselines first in each round, whose code does not depend on the method's
grid:
  algo: [sac, sac-lag, cvpo, dreamerv3, safedreamer, wmrmoe]
  training.seed: [0, 1, 2]
budget:
  stop_env_steps: 110000
  eval_episodes: 100
  densities: [low, medium, high]
  checkpoint_every: 10
max_concurrent_trials: 1
criteria:
  - {metric: SR, op: ">=", value: 97.8, density: medium, cell: "algo=wmrmoe"}
smoke:
  preset: debug
  env: {vehicles_count: 8, duration: 3.0}
  grid:
    algo: [wmrmoe, safedreamer, dreamerv3, sac, sac-lag, cvpo]
    training.seed: [0]
  runners: {num_env_runners: 1, num_envs_per_runner: 1, rollout_fragment_length: 20}
  budget: {stop_env_steps: 100, eval_episodes: 1, densities: [medium], checkpoint_every: 2}
