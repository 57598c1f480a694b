"""Kept freed memory: a large tensor allocated again after it was freed takes no new pages; the
``l2l`` command keeps freed memory unless the user set malloc up through the environment.

Each case runs in its own interpreter, so the test process keeps its C library's defaults.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from nmhw.memory import _glibc

PROBE = """
import json, resource, statistics, sys
import torch
from nmhw.memory import keep_freed_memory
taken = keep_freed_memory() if sys.argv[1] == "keep" else None
faults = []
for _ in range(12):  # the first few grow a kept heap to hold the block (posix_memalign'd)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    torch.ones(72 * 2**20 // 4)  # written (not just allocated), so every page is touched
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(json.dumps({"taken": taken, "median_faults": statistics.median(faults[6:])}))
"""

CLI_PROBE = """
import json, sys
import nmhw.memory
calls = []
nmhw.memory.keep_freed_memory = lambda: calls.append(1) or True
import l2l.cli
sys.argv = ["l2l", "eprop", "info"]
try:
    l2l.cli.console_main()
finally:
    print(json.dumps({"kept": bool(calls)}), file=sys.stderr)
"""


def _probe(mode: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True
    ).stdout
    return json.loads(out.splitlines()[-1])


@pytest.mark.skipif(_glibc() is None, reason="the C library is not glibc")
def test_kept_memory_serves_a_freed_tensor_again_without_page_faults():
    default, kept = _probe("default"), _probe("keep")
    assert kept["taken"] is True
    assert default["median_faults"] > 1000  # glibc hands 72 MB (18,432 pages) back on each free
    assert kept["median_faults"] < default["median_faults"] / 20


@pytest.mark.parametrize("environment", [{}, {"MALLOC_MMAP_MAX_": "65536"}])
def test_the_l2l_command_keeps_freed_memory_unless_malloc_is_set_in_the_environment(
    environment,
):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MALLOC_", "GLIBC_"))}
    result = subprocess.run(
        [sys.executable, "-c", CLI_PROBE],
        capture_output=True,
        text=True,
        env={**env, **environment},
    )
    assert json.loads(result.stderr.splitlines()[-1]) == {"kept": not environment}
