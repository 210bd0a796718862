#!/usr/bin/env bash
# The friction case study end to end, the way a user's CI would chain the stages.
# SCALE=quick (seconds; a smoke test, rough numbers) | laptop (default: minutes on a 2-core CPU) | paper (hours); STORE=folder.
set -euo pipefail
SCALE=${SCALE:-laptop}
STORE=${STORE:-.harmonicff}
harmonicff simulate --plant friction --scale "$SCALE" --store "$STORE"
harmonicff spectra --plant friction --store "$STORE"
harmonicff fit-surrogate --plant friction --store "$STORE"
harmonicff fit-generator --plant friction --store "$STORE"
for ref in sin7deg sin10deg; do
  harmonicff validate --plant friction --ref "$ref" --store "$STORE"
done
