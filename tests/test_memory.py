"""Kept freed memory: a large tensor allocated again after it was freed takes no new pages.

Each case runs in its own interpreter, so the test process keeps its C library's defaults.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from nmhw.memory import _glibc

PROBE = """
import json, resource, sys
import torch
from nmhw.memory import keep_freed_memory
taken = keep_freed_memory() if sys.argv[1] == "keep" else None
if sys.argv[1] == "restored":
    keep_freed_memory()
    taken = keep_freed_memory(False)
for _ in range(2):  # allocated and freed: a heap that keeps freed memory has grown to hold it
    torch.ones(72 * 2**20 // 4)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    torch.ones(72 * 2**20 // 4)  # written (not just allocated), so every page is touched
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(json.dumps({"taken": taken, "faults_per_tensor": faults / 5}))
"""

PAGES = 72 * 2**20 // 4096


def _probe(mode: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True
    ).stdout
    return json.loads(out.splitlines()[-1])


@pytest.mark.skipif(_glibc() is None, reason="the C library is not glibc")
def test_kept_memory_serves_a_freed_tensor_again_without_page_faults():
    default, kept, restored = (_probe(m) for m in ("default", "keep", "restored"))
    assert kept["taken"] is True and restored["taken"] is True
    assert default["faults_per_tensor"] > PAGES / 2  # glibc hands 72 MB back on every free
    assert kept["faults_per_tensor"] < PAGES / 100
    assert restored["faults_per_tensor"] > PAGES / 2  # keep_freed_memory(False) undoes it
