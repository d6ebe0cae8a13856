"""How busy the machine is: timings taken while other processes use the CPUs are slow by
their share, so the benchmarks and the reproduction's ETA probe measure it and say so."""

from __future__ import annotations

import os
import time

import psutil

BUSY_LIMIT = 0.10
"""A measurement during which other processes (or the hypervisor's steal) took more than this
share of the CPUs is contended: it is retried, and flagged if it stays so."""


class CpuMonitor:
    """Share of the machine's CPU time taken by everything but this process (incl. steal)
    between :meth:`start` and :meth:`other_share`."""

    def __init__(self) -> None:
        self.proc = psutil.Process()
        self.ncpu = len(os.sched_getaffinity(0))
        self.start()

    @staticmethod
    def _busy() -> float:
        t = psutil.cpu_times()
        return t.user + t.nice + t.system + t.irq + t.softirq + t.steal

    def _own(self) -> float:
        t = self.proc.cpu_times()
        return t.user + t.system

    def start(self) -> None:
        self.t0, self.busy0, self.own0 = time.perf_counter(), self._busy(), self._own()

    def other_share(self) -> float:
        wall = max(time.perf_counter() - self.t0, 1e-9)
        other = (self._busy() - self.busy0) - (self._own() - self.own0)
        return max(0.0, other / (wall * self.ncpu))
