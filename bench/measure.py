"""What every benchmark shares: the header of its results file, and running a command in a child process
to report wall time and peak resident memory (process tree)."""

from __future__ import annotations

import platform
import subprocess
import sys
import time
from dataclasses import dataclass

import psutil


def results_header(module: str) -> dict[str, str]:
    """The command that ran ``module`` (with this process's arguments), the machine and the date: the first
    keys of every bench/*/results*.json, so a figure can be traced to the run that made it."""
    machine = (f"{platform.processor() or platform.machine()}, {psutil.cpu_count()} cores, "
               f"{psutil.virtual_memory().total / 2**30:.0f} GiB")
    return {"command": " ".join([f"python -m {module}", *sys.argv[1:]]), "machine": machine,
            "date": time.strftime("%Y-%m-%d")}


@dataclass(frozen=True)
class Measured:
    seconds: float
    peak_rss_mb: float
    returncode: int


def run_measured(cmd: list[str], env: dict[str, str] | None = None, poll_s: float = 0.05) -> Measured:
    """Wall time and peak RSS (sum over the child and its descendants, sampled every poll_s)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ps = psutil.Process(proc.pid)
    peak = 0
    while proc.poll() is None:
        try:
            rss = ps.memory_info().rss + sum(c.memory_info().rss for c in ps.children(recursive=True))
            peak = max(peak, rss)
        except psutil.Error:
            pass
        time.sleep(poll_s)
    seconds = time.perf_counter() - t0
    if proc.returncode not in (0, 1):
        raise RuntimeError(f"{cmd} failed ({proc.returncode}): {proc.stderr.read().decode()[-2000:]}")
    return Measured(seconds, peak / 2**20, proc.returncode)
