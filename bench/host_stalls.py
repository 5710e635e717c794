"""How long this host keeps a runnable process waiting: the floor under any latency percentile measured here.

    python bench/host_stalls.py [--seconds 10]

Sleeps 1 ms at a time and records how late each wake-up came. On an idle machine of its own a wake-up is late by
well under 1 ms; a virtual machine whose vCPUs the hypervisor deschedules shows late wake-ups of tens to hundreds of
milliseconds, and every request in flight during one of them waits as long (docs/BENCHMARKS.md, "Service").
"""

from __future__ import annotations

import argparse
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    late: list[float] = []
    end = time.perf_counter() + args.seconds
    while time.perf_counter() < end:
        t = time.perf_counter()
        time.sleep(0.001)
        late.append(time.perf_counter() - t - 0.001)
    late.sort()
    n = len(late)
    counts = {ms: sum(x > ms / 1e3 for x in late) for ms in (10, 30, 50, 100)}
    p50, p99, worst = 1e3 * late[n // 2], 1e3 * late[int(0.99 * n)], 1e3 * late[-1]
    over = ", ".join(f"{k} ms: {v}" for k, v in counts.items())
    print(f"{n} wake-ups in {args.seconds:g} s: p50 late {p50:.2f} ms, p99 {p99:.2f} ms, max {worst:.1f} ms; "
          f"late by more than {over}")


if __name__ == "__main__":
    main()
