name: ablations
description: >
  The paper's MoE ablation (Table "Ablation Study on MoE Components"): without the router
  (uniform weights), without the RL expert, without the GMM (memory) expert, without the rule
  expert, one-Gaussian CEM in place of GMM-CCEM (plain_cem), and the full method; two training
  seeds each at the main command's budget and runners (110 000 env steps, 2 runners x 4 envs;
  the paper trains 3e5 steps: --spec-set budget.stop_env_steps=300000), 100 episodes of the test
  bank at medium density.
success: >
  Paper: the full method has the highest AER and SR and the lowest AEC (166.8 / 97.8 % / 11.3);
  w/o GMM expert has the lowest SR (74.5 %); w/o rule expert the highest speed and a high cost.
  Check: full >= every ablation in SR at medium density.
preset: cpu
reference: "ablation=full"  # every other cell minus this one, paired by training seed and episode
grid:
  ablation: [full, no_router, no_rl_expert, no_gmm_expert, no_rule_expert, plain_cem]
  training.seed: [0, 1]
runners: {num_env_runners: 2, num_envs_per_runner: 4}
budget:
  stop_env_steps: 110000
  eval_episodes: 100
  densities: [medium]
  checkpoint_every: 20
criteria:
  - {metric: SR, op: ">=", value: 97.8, density: medium, cell: "ablation=full"}
smoke:
  preset: debug
  env: {vehicles_count: 8, duration: 3.0}
  grid:
    ablation: [full, no_router, no_rl_expert, no_gmm_expert, no_rule_expert, plain_cem]
    training.seed: [0]
  budget: {stop_env_steps: 40, eval_episodes: 1, densities: [medium], checkpoint_every: 2}
  runners: {num_env_runners: 1, num_envs_per_runner: 1, rollout_fragment_length: 20}
