#!/usr/bin/env bash
# The electrohydraulic actuator case study end to end, the way a user's CI would chain the stages.
# SCALE=quick (seconds) | laptop (default: about half an hour on a 2-core CPU) | paper (hours); STORE=folder.
set -euo pipefail
SCALE=${SCALE:-laptop}
STORE=${STORE:-.harmonicff}
harmonicff simulate --plant eha --scale "$SCALE" --store "$STORE"
harmonicff spectra --plant eha --store "$STORE"
harmonicff fit-surrogate --plant eha --store "$STORE"
harmonicff fit-generator --plant eha --store "$STORE"
for ref in twoharm threeharm square45mm; do
  harmonicff validate --plant eha --ref "$ref" --store "$STORE"
done
