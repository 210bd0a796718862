#!/usr/bin/env bash
# The simulation benchmark of this checkout and of an earlier commit, one after the other on this machine,
# each with a fresh torch.compile cache (a cache filled by other runs can hand over kernels compiled for
# another batch size). Usage: examples/bench_against_commit.sh [COMMIT] [bench options...]
# Default: the EHA at the paper's settings against d9f6eb4 (the kernel before it worked on the state's
# components, i.e. before inductor vectorised it). Takes ~5 min on 2 cores; run it on a quiet machine.
set -euo pipefail
cd "$(dirname "$0")/.."
old=${1:-d9f6eb4}
shift || true
args=("$@")
if [ ${#args[@]} -eq 0 ]; then
  args=(--plant eha --scale paper --batch 10000 --batch 100000 --settle-batch 131072 --ivp-samples 6)
fi
work=$(mktemp -d)
trap 'git worktree remove --force "$work/old" >/dev/null 2>&1 || true; rm -rf "$work"' EXIT
git worktree add --detach "$work/old" "$old" >/dev/null
echo "== $old"
(cd "$work/old" && TORCHINDUCTOR_CACHE_DIR="$work/cache_old" PYTHONPATH="$work/old" \
  python3 -m harmonicff bench "${args[@]}" --out "$work/old.md") >/dev/null
cat "$work/old.md"
echo "== this checkout ($(git rev-parse --short HEAD)$(git diff --quiet || echo ', modified'))"
TORCHINDUCTOR_CACHE_DIR="$work/cache_new" python3 -m harmonicff bench "${args[@]}" --out "$work/new.md" >/dev/null
cat "$work/new.md"
