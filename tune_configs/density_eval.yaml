name: density_eval
description: >
  Evaluate given checkpoints at low / medium / high density with N episodes each (paper Table I:
  100 independent trials per condition). Edit `checkpoints:` to point at `wmrmoe train` runs.
success: >
  Paper Table I: WM-RMoE SR 100 / 97.8 / 91.6 % at low / medium / high.
kind: eval
checkpoints: [runs/wmrmoe]
budget:
  eval_episodes: 100
  densities: [low, medium, high]
criteria:
  - {metric: SR, op: ">=", value: 97.8, density: medium}
smoke:
  env: {vehicles_count: 8, duration: 3.0}
  budget: {eval_episodes: 2, densities: [low, medium, high]}
