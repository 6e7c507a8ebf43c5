#!/usr/bin/env bash
# A user's installation without the Makefile: a fresh venv in a new folder under /tmp, PyTorch,
# then `pip install` of this checkout (a real, non-editable install, from a copy of the files a
# clone would have), and the installed command run from outside the checkout: --version, the
# bundled example at 320 px (the PLY must have points), `raymvs settings`. Run by hand (a few
# minutes; it downloads what pip's cache lacks):
#
#   benchmarks/fresh_install.sh                    (from anywhere; PYTHON=..., KEEP=1 keeps it)
#   TORCH='torch --index-url https://download.pytorch.org/whl/cpu' benchmarks/fresh_install.sh
#
# The transcript is also written to $LOG.
set -euo pipefail

REPO=$(cd "$(dirname "$0")/.." && pwd)
PYTHON=${PYTHON:-python3}
# the CPU build of torch 2.13.0 lies on this project's machines; elsewhere the README's line,
# `pip install torch --index-url https://download.pytorch.org/whl/cpu`, is the CPU build
TORCH=${TORCH:-torch==2.13.0}
KEEP=${KEEP:-0}
LOG=${LOG:-/tmp/raymvs-fresh-install.log}
WORK=$(mktemp -d /tmp/raymvs-fresh-install.XXXXXX)
cleanup() { if [ "$KEEP" = 1 ]; then echo "kept $WORK"; else rm -rf "$WORK"; fi; }
trap cleanup EXIT
exec > >(tee "$LOG") 2>&1
cd "$WORK"  # outside the checkout: `raymvs` must run from the installed package

# this machine's pip configuration names local indexes that lack most packages: one warning each
quiet() {
    "$@" 2>&1 | { grep -v 'is ignored: it is neither a file nor a directory' || true; }
    return "${PIPESTATUS[0]}"
}
step() { echo; echo "\$ $*"; }

echo "== $(date -u '+%F %T') UTC, $($PYTHON --version 2>&1), $(uname -sm), in $WORK"
# what a clone of the working tree holds: tracked and untracked files that git does not ignore
mkdir src
if git -C "$REPO" rev-parse --git-dir >/dev/null 2>&1; then
    git -C "$REPO" ls-files -z --cached --others --exclude-standard |
        tar -C "$REPO" --null -T - --ignore-failed-read -cf - 2>/dev/null | tar -C src -xf -
else
    tar -C "$REPO" --exclude=./.venv --exclude='*.egg-info' --exclude=./build -cf - . | tar -C src -xf -
fi

t0=$SECONDS
step "$PYTHON" -m venv venv
"$PYTHON" -m venv venv
# shellcheck disable=SC1091
. venv/bin/activate
step pip install --upgrade pip
quiet pip install -q --upgrade pip
step pip install "$TORCH"
# shellcheck disable=SC2086
quiet pip install -q $TORCH
step pip install "$REPO  (copied to $WORK/src)"
quiet pip install -q ./src
echo "installed in $((SECONDS - t0)) s"
step pip check
quiet pip check
python -c "import raymvs_cli, torch; print('raymvs_cli from', raymvs_cli.__file__); print('torch', torch.__version__)"

step raymvs --version
raymvs --version

step raymvs reconstruct "$REPO/examples/tabletop/images" OUT/out.ply --max-size 320
t0=$SECONDS
raymvs reconstruct "$REPO/examples/tabletop/images" OUT/out.ply --max-size 320
echo "reconstructed in $((SECONDS - t0)) s"
python - OUT/out.ply <<'EOF'
import sys
from pathlib import Path

path = Path(sys.argv[1])
if not path.is_file():
    sys.exit(f"FAIL: {path} was not written")
with path.open("rb") as f:
    header = []
    while (line := f.readline()) and line.strip() != b"end_header":
        header.append(line.decode("ascii", "replace").strip())
count = next((int(h.split()[2]) for h in header if h.startswith("element vertex")), 0)
print(f"{path}: {path.stat().st_size} bytes, {header[1] if len(header) > 1 else '?'}, "
      f"{count} points")
if count <= 0:
    sys.exit(f"FAIL: {path} has no points")
EOF

step "raymvs settings | head"
if raymvs settings > settings.txt 2>&1; then
    head settings.txt
else
    echo "raymvs settings failed (exit $?), its output:"
    head settings.txt
    exit 1
fi
echo
echo "== fresh install: OK"
