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


CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
_held: list[int] = []  # open PM QoS requests: a request lasts while its file stays open


def add_cpu_latency_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cpu-latency-us", type=int, metavar="US",
                   help="while running, ask the kernel to keep idle CPUs within US microseconds of waking up "
                        "(PM QoS through /dev/cpu_dma_latency; 0 keeps them polling, as low-latency tuning profiles do). "
                        "A cycle's work that starts on a CPU waking from a deep idle state runs slower. Needs root")


def hold_cpu_latency(us: int | None, device: str = CPU_LATENCY_DEVICE) -> str | None:
    """Hold a CPU wake-up latency request of ``us`` microseconds for the life of this process; returns why it failed, or None."""
    if us is None:
        return None
    if us < 0:
        return f"--cpu-latency-us must be >= 0, got {us}"
    import os
    import struct

    try:
        fd = os.open(device, os.O_WRONLY)
    except OSError as exc:
        return f"--cpu-latency-us: cannot open {device} ({exc.strerror}); it needs root and a kernel with PM QoS"
    try:
        os.write(fd, struct.pack("i", us))
    except OSError as exc:
        os.close(fd)
        return f"--cpu-latency-us: writing {us} to {device} failed ({exc.strerror})"
    _held.append(fd)
    return None


def current_cpu_latency_us(device: str = CPU_LATENCY_DEVICE) -> int:
    """The kernel's current CPU wake-up latency target (the smallest request held by any process)."""
    import struct

    with open(device, "rb") as f:
        return struct.unpack("i", f.read(4))[0]
