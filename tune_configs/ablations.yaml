name: ablations
description: >
  The paper's MoE ablation (Table "Ablation Study on MoE Components"): without the router
  (uniform weights), without the RL expert, without the GMM (memory) expert, without the rule
  expert, and the full method; three seeds each, medium density.
success: >
  Paper: the full method has the highest AER and SR and the lowest AEC (166.8 / 97.8 % / 11.3);
  w/o GMM expert has the lowest SR (74.5 %); w/o rule expert the highest speed and a high cost.
  Check: full >= every ablation in SR at medium density.
preset: cpu
grid:
  ablation: [full, no_router, no_rl_expert, no_gmm_expert, no_rule_expert]
  training.seed: [0, 1, 2]
budget:
  stop_env_steps: 300000
  eval_episodes: 100
  densities: [medium]
  checkpoint_every: 20
criteria:
  - {metric: SR, op: ">=", value: 97.8, density: medium, cell: "ablation=full"}
smoke:
  preset: debug
  env: {vehicles_count: 8, duration: 3.0}
  grid:
    ablation: [full, no_router, no_rl_expert, no_gmm_expert, no_rule_expert]
    training.seed: [0]
  budget: {stop_env_steps: 40, eval_episodes: 1, densities: [medium], checkpoint_every: 2}
  runners: {rollout_fragment_length: 20}
