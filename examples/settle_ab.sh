#!/usr/bin/env bash
# Settling of this checkout against an earlier commit, interleaved old/new/old/new, each in its own
# process (two torch processes at once would slow each other). Usage:
#   examples/settle_ab.sh [COMMIT] [PLANT] [SIGNALS]     default: 70d0471 (before the fixed-slot pool) eha 131072
# e.g. examples/settle_ab.sh 4c89be8 eha 131072: the compiled kernel before its parameters were constants
set -euo pipefail
cd "$(dirname "$0")/.."
old=${1:-70d0471}; plant=${2:-eha}; signals=${3:-131072}
work=$(mktemp -d)
trap 'git worktree remove --force "$work/old" >/dev/null 2>&1 || true; rm -rf "$work"' EXIT
git worktree add --detach "$work/old" "$old" >/dev/null
for _ in 1 2; do
  (cd "$work/old" && PYTHONPATH="$work/old" python3 "$OLDPWD/examples/settle_ab.py" old "$plant" "$signals")
  PYTHONPATH="$PWD" python3 examples/settle_ab.py new "$plant" "$signals"
done
