"""The training commands' C heap setting (intentd.tools.allocator): freed memory is kept and
reused, so a pattern of large temporaries stops faulting in fresh pages; the daemon keeps the
C library's defaults."""
from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

from intentd.tools import allocator

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# Five 4 MB arrays at once, then all freed, forty times: with glibc's defaults the freed top of
# the heap exceeds its trim threshold and goes back to the system, so every round faults its
# pages in again; kept, the rounds after the first reuse mapped pages.
_PATTERN = """
import json, resource, sys
import numpy as np
if sys.argv[1] == "keep":
    from intentd.tools.allocator import keep_freed_memory
    assert keep_freed_memory()
def round_():
    arrays = [np.ones(500_000) for _ in range(5)]
    return sum(float(a[0]) for a in arrays)
round_()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(40):
    round_()
print(json.dumps({"faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _PATTERN, mode], check=True, capture_output=True, text=True).stdout
    return json.loads(out)["faults"]


@pytest.mark.skipif(not GLIBC, reason="the setting is glibc's")
def test_kept_heap_stops_refaulting_freed_temporaries():
    default, kept = _faults("default"), _faults("keep")
    pages_per_round = 5 * 500_000 * 8 // 4096
    # the default heap faults at least a round's pages many times over; the kept one a small
    # fraction of one round (interpreter noise), since the same pages are reused
    assert default > 10 * pages_per_round
    assert kept < pages_per_round
    assert default > 20 * max(kept, 1)


@pytest.mark.skipif(not GLIBC, reason="the setting is glibc's")
def test_keep_freed_memory_is_idempotent_and_reported():
    code = ("from intentd.tools import allocator as a; "
            "print(a.is_kept(), a.keep_freed_memory(), a.keep_freed_memory(), a.is_kept())")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.split()
    assert out == ["False", "True", "True", "True"]


def test_the_daemon_does_not_set_it():
    # the daemon's import set keeps the C library's defaults: nothing under daemon/ reaches it
    code = "import sys, intentd.daemon.main; print('intentd.tools.allocator' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.strip()
    assert out == "False"
    assert allocator.MMAP_THRESHOLD <= 32 * 1024 * 1024  # the most every glibc version accepts
