"""keep_freed_memory: freed large blocks stay in the process (reused) instead of going back to the OS."""

import subprocess
import sys

import pytest

_CHILD = """
import sys, torch
from tokenadapt.runtime import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "keep" else None
def rss_mib():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
before = rss_mib()
x = torch.empty(64 * 2**20 // 4).fill_(1.0)  # 64 MiB, past glibc's mmap threshold
del x
print(applied, rss_mib() - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc: Linux only")
def test_freed_large_block_stays_resident_only_when_kept():
    def run(mode):
        out = subprocess.run([sys.executable, "-c", _CHILD, mode], capture_output=True, text=True, check=True)
        applied, grown = out.stdout.split()
        return applied, float(grown)

    applied, kept = run("keep")
    _, released = run("default")
    assert applied == "True"
    assert kept > 48  # the 64 MiB block is still mapped, ready for the next step
    assert released < 16  # by default glibc munmaps it on free


def test_idempotent():
    from tokenadapt.runtime import keep_freed_memory

    first = keep_freed_memory()
    assert keep_freed_memory() is first
