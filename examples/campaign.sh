#!/usr/bin/env bash
# A rig campaign end to end, as a user's CI runs it: harmonicff drives the rig (acquire --budget: a
# space-filling start, then rounds placed where G's inputs live, until the rig-time budget is spent),
# then fit-generator, validate and export as on simulated data. Killed and started again, the same
# command resumes and replays nothing the rig recorded.
# The rig here is the virtual rig process (the physics model, 30 dB output noise). On a real rig:
#   --rig command --rig-command 'your_rig_script {folder}'   or   --rig opcua --endpoint opc.tcp://HOST:4840
# SCALE=quick (a smoke test: minutes, rough numbers) | rig (default: the scale the README's study uses)
# PLANT=friction|eha; BUDGET=rig time (default 1h; quick: 500s); STORE=folder; OUT=waveform folder;
# START=share of the budget for the space-filling start (default: the recipe's [campaign] table, so
# friction 0.3 and EHA 0.5, the fractions the README's rig-time study measured best).
set -euo pipefail
SCALE=${SCALE:-rig}
PLANT=${PLANT:-friction}
STORE=${STORE:-.harmonicff}
OUT=${OUT:-feedforward}
if [ "$SCALE" = quick ]; then BUDGET=${BUDGET:-500s}; ROUNDS=${ROUNDS:-1}; else BUDGET=${BUDGET:-1h}; ROUNDS=${ROUNDS:-5}; fi
if [ "$PLANT" = friction ]; then REFS="sin10deg sin7deg"; else REFS="twoharm threeharm square45mm"; fi
harmonicff acquire --plant "$PLANT" --scale "$SCALE" --rig virtual --budget "$BUDGET" --rounds "$ROUNDS" \
  ${START:+--start-fraction "$START"} --store "$STORE"
harmonicff fit-generator --plant "$PLANT" --store "$STORE"
for ref in $REFS; do
  harmonicff validate --plant "$PLANT" --ref "$ref" --store "$STORE"
  harmonicff export --plant "$PLANT" --ref "$ref" --rate 1000 --out "$OUT/$ref.csv" --store "$STORE"
done
