#!/usr/bin/env bash
# Reproduce a case study at a scale and copy its validation figures and reports to docs/results/<plant>/<ref>/.
# Usage: PLANT=friction SCALE=laptop bash examples/reproduce.sh   (PLANT=eha for the actuator)
set -euo pipefail
PLANT=${PLANT:-friction}
SCALE=${SCALE:-laptop}
STORE=${STORE:-.harmonicff}
OUT=${OUT:-docs/results}
harmonicff run --plant "$PLANT" --scale "$SCALE" --store "$STORE"
case "$PLANT" in
  friction) REFS="sin7deg sin10deg" ;;
  eha) REFS="twoharm threeharm square45mm" ;;
esac
for ref in $REFS; do
  key=$(harmonicff validate --plant "$PLANT" --ref "$ref" --store "$STORE" --json --quiet |
        python3 -c 'import json, sys; print(json.load(sys.stdin)["key"][:16])')
  mkdir -p "$OUT/$PLANT/$ref/figures"
  cp "$STORE/validate/$key/figures/"*.png "$OUT/$PLANT/$ref/figures/"
  cp "$STORE/validate/$key/report.md" "$STORE/validate/$key/report.json" "$OUT/$PLANT/$ref/"
  echo "$ref -> $OUT/$PLANT/$ref"
done
