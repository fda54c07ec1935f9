#!/bin/bash
# Rebuilds front.md, front.png and paired.md here from the sweep's kept outputs (no Ray). The sweep:
#   wmrmoe tune tune_configs/dh_tuning.yaml --out runs/dh_tuning --workers 2 [--resume]
set -e
cd "$(dirname "$0")/../../../.."
R=docs/records/2026-12-25/dh-front
wmrmoe report front $R --out $R/front.md --plot $R/front.png
python - <<'PY' > $R/paired.md
from wmrmoe_ray.eval.outputs import read_parquet_records
from wmrmoe_ray.report.sweep_table import paired_against, paired_markdown

records = read_parquet_records("docs/records/2026-12-25/dh-front/episodes.parquet")
print("\n".join(paired_markdown(paired_against(records, "planner.cost_budget=0.7148"))).strip())
PY
