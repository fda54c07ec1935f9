#!/bin/bash
# Rebuilds table.md and curves.png here from the kept records (no Ray). Needs wmrmoe on PATH.
set -e
cd "$(dirname "$0")/../../../.."
R=docs/records/2026-12-25/dh023
D=docs/records/2026-12-24
python $R/table.py > $R/table.md
G1="d_H 1.5 (the preset)=$D/main+$D/c1"
G2="d_H 0.23=$R/dh023-0"
[ -f $R/dh023-1/results.parquet ] && G2="$G2+$R/dh023-1"
wmrmoe report curves "$G1" "$G2" --max-env-steps 110000 --bin-steps 10000 --out $R/curves.md --plot $R/curves.png
