#!/usr/bin/env bash
# The electrohydraulic actuator case study end to end, the way a user's CI would chain the stages.
# SCALE=quick (seconds) | laptop (default) | paper (hours); STORE=folder.
set -euo pipefail
SCALE=${SCALE:-laptop}
STORE=${STORE:-.harmonicff}
harmonicff simulate --plant eha --scale "$SCALE" --store "$STORE"
harmonicff spectra --plant eha --store "$STORE"
