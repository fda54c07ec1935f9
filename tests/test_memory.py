"""rllib/memory.py: memory freed by a plan stays with the env runner's process (glibc)."""

import subprocess
import sys

import pytest

SCRIPT = """
import sys, torch
from wmrmoe_ray.rllib.memory import keep_freed_memory
def rss():
    for line in open('/proc/self/status'):
        if line.startswith('VmRSS'):
            return int(line.split()[1]) / 1024
kept = keep_freed_memory() if sys.argv[1] == 'keep' else None
x = torch.ones(4 * 1024 * 1024)  # 16 MiB: above glibc's default mmap threshold, below ours
peak = rss()
del x
print(kept, peak - rss())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_freed_planner_memory_is_kept_only_when_asked():
    def freed(mode):
        out = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, check=True)
        kept, drop = out.stdout.split()
        return kept, float(drop)

    kept, drop = freed("keep")
    assert kept == "True" and drop < 4.0, drop  # still resident after the free
    kept, drop = freed("default")
    assert kept == "None" and drop > 14.0, drop  # glibc returned it at once
