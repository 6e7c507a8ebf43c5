"""The C allocator keeps freed memory (raymvs_cli/core/memory.py): fewer page faults, the user's own
allocator settings left alone."""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="glibc's allocator settings are Linux-only"
)

PROBE = """
import ctypes, resource
{first}
from raymvs_cli.core.memory import keep_freed_memory
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = (ctypes.c_void_p,)
libc.memset.argtypes = (ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t)
n = 40 << 20  # a 40 MB block (a 640x512 cost volume's size), written whole, freed, 20 times
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    p = libc.malloc(n); libc.memset(p, 1, n); libc.free(p)
print(keep_freed_memory(), (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 20)
"""


def _faults(env_set: dict[str, str], import_raymvs: bool) -> tuple[str, float]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MALLOC_", "GLIBC_TUN"))}
    env.update(env_set)
    first = "from raymvs_cli.core.runtime import prepare_process; prepare_process()"
    code = PROBE.format(first=first if import_raymvs else "")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    applied, faults = out.stdout.split()
    return applied, float(faults)


def test_freed_tensors_pages_stay_mapped_unless_the_user_tuned_the_allocator():
    # without raymvs's setting each new 40 MB block faults in its ~10,000 pages again
    _, plain = _faults({"GLIBC_TUNABLES": "glibc.malloc.check=0"}, import_raymvs=True)
    applied, kept = _faults({}, import_raymvs=True)
    if applied != "True":
        pytest.skip("not glibc: the allocator is left alone")
    assert plain > 5000
    assert kept < 0.1 * plain  # only the first block's pages (1 / 20)
    # the user's own settings win: nothing changed, keep_freed_memory says so
    applied, theirs = _faults({"MALLOC_TRIM_THRESHOLD_": "0"}, import_raymvs=True)
    assert applied == "False" and theirs > 5000
