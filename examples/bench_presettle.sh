#!/usr/bin/env bash
# Presettling on (the EHA paper recipe: 10 x dt to 1e-6 m) against off (the same recipe with
# presettle_factor = 1), on, off, on, off, each in its own process, so the machine's drift shows.
# One paper-scale block of 524 288 trajectories each; ~12 min on 2 cores; run it on a quiet machine.
# Usage: examples/bench_presettle.sh [bench options...]   (default: --settle-batch 524288)
set -euo pipefail
cd "$(dirname "$0")/.."
args=("$@")
if [ ${#args[@]} -eq 0 ]; then
  args=(--batch 100000 --settle-batch 524288 --ivp-samples 8)
fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
sed -e 's/^presettle_factor = 10 /presettle_factor = 1  /' -e 's/^name = "eha"/name = "eha-plain"/' \
  stages/eha.toml > "$work/eha_plain.toml"
grep -q '^presettle_factor = 1 ' "$work/eha_plain.toml" || { echo "could not switch presettling off" >&2; exit 1; }
export TORCHINDUCTOR_CACHE_DIR="$work/cache"
for round in 1 2; do
  for recipe in eha "$work/eha_plain.toml"; do
    python3 -m harmonicff bench --plant "$recipe" --scale paper "${args[@]}" --out "$work/r.md" >/dev/null
    echo "== round $round: $(basename "$recipe")"
    grep -E "to steady state|×" "$work/r.md"
  done
done
