#!/usr/bin/env bash
# The test-rig workflow end to end: no simulate stage. The excitation goes out as files, a rig plays
# and records them, and the recordings come back in through `harmonicff import`.
# Here the "rig" is examples/virtual_rig.py: the friction model behind a data logger that adds white
# noise to y at SNR dB (default 30) and samples at RATE Hz (default 333.3: not a whole number of
# samples per 1 s period, so import resamples). On a real rig, replace that one line by your rig.
# SCALE=quick | laptop (default); STORE=folder; RUN=export/recording folder.
set -euo pipefail
SCALE=${SCALE:-laptop}
STORE=${STORE:-.harmonicff}
RUN=${RUN:-rig_run}
SNR=${SNR:-30}
RATE=${RATE:-333.3}
HERE=$(cd "$(dirname "$0")" && pwd)
rm -rf "$RUN"
harmonicff excite --plant friction --scale "$SCALE" --export "$RUN" --format zarr
python3 "$HERE/virtual_rig.py" "$RUN" --rate "$RATE" --periods 4 --snr "$SNR"     # <- the rig
harmonicff import "$RUN" --store "$STORE"
harmonicff spectra --plant friction --store "$STORE"
harmonicff fit-surrogate --plant friction --store "$STORE"
harmonicff fit-generator --plant friction --store "$STORE"
harmonicff validate --plant friction --ref sin10deg --store "$STORE"      # the report states the SNR
harmonicff export --plant friction --ref sin10deg --rate 1000 --out "$RUN/feedforward/sin10deg.csv" --store "$STORE"
