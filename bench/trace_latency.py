"""Per-hop latency of a recorded run: joints -> distance report -> closest -> override, from the recorder's receive times.

usage: python bench/trace_latency.py TRACE.mcap
"""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from protocol import keys  # noqa: E402
from protocol.errors import ProtocolError  # noqa: E402
from protocol.messages import TYPE_OF_KIND, decode  # noqa: E402
from services.recorder.core import read_messages  # noqa: E402


def main() -> int:
    path = sys.argv[1]
    seen: dict = defaultdict(dict)  # (robot, cycle) -> stage -> log time
    for _schema, ch, m in read_messages(path):
        try:
            k = keys.parse(ch.topic)
        except ProtocolError:
            continue
        if k.kind not in ("joints", "distance", "closest", "override"):
            continue
        msg = decode(m.data, TYPE_OF_KIND[k.kind])
        seen[(msg.robot, msg.cycle)].setdefault(k.kind, m.log_time)
    hops = [("joints", "distance"), ("distance", "closest"), ("closest", "override"), ("joints", "override")]
    by = defaultdict(list)
    for (robot, _), st in seen.items():
        for a, b in hops:
            if a in st and b in st:
                by[(robot, a, b)].append((st[b] - st[a]) / 1e6)
    for (robot, a, b), v in sorted(by.items()):
        v = np.array(v)
        print(f"{robot:6s} {a:>8s} -> {b:<8s} median {np.median(v):6.2f} ms  p99 {np.percentile(v, 99):6.2f} ms  ({len(v)} cycles)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
