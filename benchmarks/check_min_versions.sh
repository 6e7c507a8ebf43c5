#!/usr/bin/env bash
# The dependency floors: does raymvs pass its fast tests with every dependency at the lowest
# version that pyproject.toml admits, all of them at once? Run by hand, not by CI (it downloads
# torch's CUDA build, some GB, and takes 10-15 minutes on 2 cores):
#
#   benchmarks/check_min_versions.sh                     (from anywhere)
#   PIN='torch==2.13.0' benchmarks/check_min_versions.sh (replace floors: NAME==VERSION ...)
#   PYTHON=python3.12 KEEP=1 benchmarks/check_min_versions.sh
#
# It makes a venv in a fresh folder under /tmp, installs "NAME==FLOOR" for each entry of
# [project] dependencies (the ">=" bound, read with tomllib; PIN overrides by name), pytest,
# and this checkout (a copy of it, non-editable, --no-deps), runs `pip check`, prints the
# versions, then `pytest -x -m "not slow"` on the copy. The extra ray is not installed: the
# tests that need it skip, named in pytest's summary (-ra), as do those needing a CUDA GPU.
# The folder is deleted at the end unless KEEP=1; the transcript is also in $LOG.
#
# What was tried (2026-12-24, Debian 12 x86_64, CPython 3.11.7, no GPU), fast tests each time:
#   torch     2.2.0    fails: torch.is_autocast_enabled() takes no arguments (36 tests)
#             2.3.1    not run: its stub is still `def is_autocast_enabled() -> _bool`
#             2.4.0    passes (the floor); 2.13.0+cpu passes (`make setup` installs it)
#             2.14.1   passes, the slow tests too (CUDA build, run on the CPU): cap <2.15.
#                      2.15 and 2.16 were not tried (and have no Python 3.10 wheels)
#   pycolmap  3.13.0   fails: Database has no update_two_view_geometry (SfM tests)
#             4.0.0    passes (the floor; 3.10-3.12 are older than 3.13 and not tried)
#   pillow    9.0, 9.1 have no wheels for Python 3.11; open3d 0.18.0 requires pillow>=9.3.0
#             9.3.0    passes (the floor)
#   opencv-python-headless 4.8.0.76, open3d 0.18.0, click 8.1.0, rich 13.0.0, numpy 1.24.0,
#   scikit-image 0.21.0, scipy 1.10.0, matplotlib 3.7.0: the floors as they were, all pass.
# Run at df3ac10 with these floors: 552 passed, 11 skipped (5 CUDA, 6 ray), 8 deselected (slow);
# 6 minutes, 129 s of them installing (pip's cache warm).
# The floors of open3d, opencv, scipy, scikit-image and matplotlib were built against numpy 1.x,
# and this check pins numpy to its floor beside them; a fresh install takes the newest of each.
# An environment that keeps one of those old builds beside numpy 2 is not what this checks.
set -euo pipefail

REPO=$(cd "$(dirname "$0")/.." && pwd)
PYTHON=${PYTHON:-python3}
PIN=${PIN:-}
KEEP=${KEEP:-0}
LOG=${LOG:-/tmp/raymvs-check-min-versions.log}
WORK=$(mktemp -d /tmp/raymvs-min-versions.XXXXXX)
cleanup() { if [ "$KEEP" = 1 ]; then echo "kept $WORK"; else rm -rf "$WORK"; fi; }
trap cleanup EXIT
exec > >(tee "$LOG") 2>&1
cd "$WORK"  # not the caller's folder: a types.py or similar there would shadow the stdlib

# this machine's pip configuration names local indexes that lack most packages: one warning each
quiet() {
    "$@" 2>&1 | { grep -v 'is ignored: it is neither a file nor a directory' || true; }
    return "${PIPESTATUS[0]}"
}

echo "== $(date -u '+%F %T') UTC, $($PYTHON --version 2>&1), $(uname -sm), in $WORK"
# the checkout as it is now (other people's edits after this moment do not reach the run)
mkdir "$WORK/src"
tar -C "$REPO" --exclude=./.venv --exclude=./.git --exclude='*.egg-info' --exclude=./build \
    --exclude=./.pytest_cache --exclude=./.ruff_cache --exclude=./examples/out -cf - . |
    tar -C "$WORK/src" -xf -

# "name>=1.2,<3" -> "name==1.2"; a dependency without ">=" is an error (nothing to check)
"$PYTHON" - "$REPO/pyproject.toml" $PIN > "$WORK/pins.txt" <<'EOF'
import re
import sys
import tomllib

with open(sys.argv[1], "rb") as f:
    deps = tomllib.load(f)["project"]["dependencies"]
override = dict(p.split("==", 1) for p in sys.argv[2:])
for dep in deps:
    req, _, marker = dep.partition(";")
    name, spec = re.fullmatch(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(.*?)\s*", req).groups()
    floors = [s.strip()[2:].strip() for s in spec.split(",") if s.strip().startswith(">=")]
    if not floors:
        sys.exit(f"error: {dep!r} in pyproject.toml has no floor (>=) to pin")
    version = override.pop(name, floors[0])
    print(f"{name}=={version}" + (f"; {marker.strip()}" if marker else ""))
if override:
    sys.exit(f"error: PIN names no dependency of pyproject.toml: {' '.join(override)}")
EOF
echo "== pins (from pyproject.toml${PIN:+, PIN=$PIN})"
cat "$WORK/pins.txt"

"$PYTHON" -m venv "$WORK/venv"
PY="$WORK/venv/bin/python"
t0=$SECONDS
quiet "$PY" -m pip install -q --upgrade pip
quiet "$PY" -m pip install -q -r "$WORK/pins.txt" pytest
quiet "$PY" -m pip install -q --no-deps "$WORK/src"
echo "== installed in $((SECONDS - t0)) s; pip check:"
quiet "$PY" -m pip check
echo "== versions"
"$PY" - "$WORK/pins.txt" <<'EOF'
import importlib.metadata as md
import re
import sys

for line in open(sys.argv[1]):
    name = re.match(r"[A-Za-z0-9._-]+", line).group()
    print(f"  {name:24} {md.version(name)}")
print(f"  {'raymvs':24} {md.version('raymvs')} (this checkout, non-editable)")
EOF

echo "== pytest -x -m 'not slow' (the fast tests)"
cd "$WORK/src"
t0=$SECONDS
rc=0
"$PY" -m pytest -q -x -m "not slow" -p no:cacheprovider --disable-warnings tests || rc=$?
echo "== pytest exit status $rc after $((SECONDS - t0)) s"
exit "$rc"
