"""argparse types the service shells share."""

from __future__ import annotations

import argparse


def positive(s: str) -> float:
    """A finite number > 0."""
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not (0 < v < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {s}")
    return v


def non_negative(s: str) -> float:
    """A finite number >= 0."""
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not (0 <= v < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {s}")
    return v


def cpu_set(s: str) -> set[int]:
    """A CPU list as taskset and /proc write it: "1", "0,2", "0-3,6"."""
    cpus: set[int] = set()
    for part in s.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise argparse.ArgumentTypeError(f"expected a CPU list like 1 or 0,2-3, got {s!r}")
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise argparse.ArgumentTypeError(f"CPU range {part!r} runs backwards")
        cpus.update(range(a, b + 1))
    return cpus


def add_cpus_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cpus", type=cpu_set, metavar="LIST",
                   help="run only on these CPUs, e.g. 1 or 0,2-3 (default: any); keeps a cycle's work off the cores other services use")


def apply_cpus(cpus: set[int] | None) -> str | None:
    """Pin this process to ``cpus``; returns why that failed, or None."""
    if not cpus:
        return None
    import os

    have = os.sched_getaffinity(0)
    if not cpus <= have:
        return f"--cpus {','.join(map(str, sorted(cpus)))}: this process may only use CPUs {','.join(map(str, sorted(have)))}"
    try:
        os.sched_setaffinity(0, cpus)
    except OSError as exc:
        return f"--cpus: {exc}"
    return None
