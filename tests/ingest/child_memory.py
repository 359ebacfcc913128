"""The peak memory of an ingest, measured in a child process of its own (the memory-bound tests of issue 11)."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

ENV = os.environ | {"FLOWPRO_NO_PROGRESS": "1", "HF_HUB_OFFLINE": "1"}

PEAK_RSS_WRAPPER = (
    "import atexit, os, runpy, sys\n"
    "def hwm():\n"
    "    kb = next(line.split()[1] for line in open('/proc/self/status') if line.startswith('VmHWM:'))\n"
    "    open(os.environ['FLOWPRO_TEST_HWM'], 'w').write(kb)\n"
    "atexit.register(hwm)\n"
    "sys.argv = ['flowpro-ingest', *sys.argv[1:]]\n"
    "runpy.run_module('flowpro_data.ingest.cli', run_name='__main__', alter_sys=True)\n")
"""Runs the ingest CLI and writes the process's own peak RSS (VmHWM, kB) at exit. getrusage's ru_maxrss of a
child would not do: a spawned child keeps the high-water mark of the process it was spawned from (pytest),
which can hide the child's own growth. The default ingest (one worker) reads and encodes in this process."""


def peak_rss_bytes(args: list[str]) -> tuple[int, int]:
    """Run the ingest CLI in a child process: (exit status, that child's peak resident memory in bytes)."""
    with tempfile.TemporaryDirectory() as d:
        hwm = Path(d) / "hwm"
        proc = subprocess.run([sys.executable, "-c", PEAK_RSS_WRAPPER, *args], env=ENV | {"FLOWPRO_TEST_HWM": str(hwm)},
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
        return proc.returncode, int(hwm.read_text()) * 1024
