"""How much the machine's two CPUs slow each other down right now.

On a virtual machine the two vCPUs may share one physical core, or the host may be busy: then
every parallel kernel runs slower, by up to ~2x, while one-thread code does not change. The
benchmarks print this check before and after their timings so that a table can be read
against the state of the machine it was measured on.

The check runs a fixed NumPy workload (sorting a 1 M array) for ``seconds`` on each CPU alone,
then on both at once (one process per CPU, pinned), and reports the paired rate as a share of
the solo rate: ~100 % is two real cores, ~50 % two hyperthreads of one.

    .venv/bin/python benchmarks/machine.py
"""

from __future__ import annotations

import os
import subprocess
import sys

_WORK = """
import os, sys, time
import numpy as np
os.sched_setaffinity(0, {int(sys.argv[1])})
a = np.random.default_rng(0).random(1_000_000)
np.sort(a)
n, t0 = 0, time.perf_counter()
while time.perf_counter() - t0 < float(sys.argv[2]):
    np.sort(a)
    n += 1
print(n / (time.perf_counter() - t0))
"""


def _rates(cpus: list[int], seconds: float) -> list[float]:
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _WORK, str(c), str(seconds)], stdout=subprocess.PIPE, text=True
        )
        for c in cpus
    ]
    return [float(p.communicate()[0]) for p in procs]


def cpu_check(seconds: float = 0.8) -> dict | None:
    """{"solo": sorts/s per CPU alone, "paired": per CPU with both busy, "share": paired /
    solo}, or None where CPUs cannot be pinned (not Linux) or there are fewer than two."""
    if not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2:
        return None
    cpus = sorted(os.sched_getaffinity(0))[:2]
    solo = [_rates([c], seconds)[0] for c in cpus]
    paired = _rates(cpus, seconds)
    share = sum(paired) / sum(solo)
    return {"solo": solo, "paired": paired, "share": share}


def describe(check: dict | None) -> str:
    if check is None:
        return "machine check: not available here"
    return (
        f"machine check: with both CPUs busy each runs at {100 * check['share']:.0f} % of its "
        f"solo speed ({sum(check['paired']):.0f} vs {sum(check['solo']):.0f} sorts/s)"
    )


if __name__ == "__main__":
    print(describe(cpu_check()))
