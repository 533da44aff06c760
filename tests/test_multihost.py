"""Two hosts (network namespaces): the controller side and the UR5 worker on one, the UR10's two shards on the other."""

import pytest

from conftest import TWO_ARM, free_port
from netns import Hosts


@pytest.fixture
def hosts():
    h = Hosts(["a", "b"])
    yield h
    h.close()


def test_shards_on_another_host_fetch_the_cell_and_complete_the_cycle(spawn, hosts, tmp_path):
    import yaml
    from pathlib import Path

    d = yaml.safe_load(Path(TWO_ARM).read_text())
    for r in d["robots"]:
        r["tool"]["mesh"] = str(Path(TWO_ARM).parent / r["tool"]["mesh"])
    d["sharding"] = {"ur10": 2}
    cellfile = tmp_path / "two_arm.yaml"
    cellfile.write_text(yaml.safe_dump(d))
    a = hosts.addr["a"]
    router = f"tcp/{a}:7447"
    on_a, on_b = hosts.prefix("a"), hosts.prefix("b")
    spawn(["router", "--listen", router, "--cell", cellfile], name="a-router", prefix=on_a).wait_output("serving cell two_arm")
    # host b: no cell file at all, from another folder
    elsewhere = tmp_path / "b"
    elsewhere.mkdir()
    for k in (0, 1):
        spawn(["worker", "two_arm", "--cell-from-network", "--robot", "ur10", "--shard", f"{k}/2", "--connect", router],
              name=f"b-worker-ur10-{k}", prefix=on_b, cwd=elsewhere, env={"CELLGUARD_CACHE": str(tmp_path / "cache-b")}, ready=True)
    spawn(["worker", cellfile, "--robot", "ur5", "--connect", router], name="a-worker-ur5", prefix=on_a, ready=True)
    spawn(["aggregator", cellfile, "--deadline-ms", "30", "--connect", router], name="a-agg", prefix=on_a, ready=True)
    port = free_port()
    spawn(["sim", cellfile, "--port", port, "--connect", router], name="a-sim", prefix=on_a, ready=True)
    spawn(["gateway", cellfile, "--controller", f"127.0.0.1:{port}", "--connect", router], name="a-gw", prefix=on_a, ready=True)
    # the test watches from host b too
    import subprocess
    import sys
    import json

    watcher = r'''
import sys, time, json, zenoh
sys.path.insert(0, sys.argv[2])
from protocol import keys
from protocol.messages import Closest, DistanceReport, decode
from services.common.zenoh_io import make_config
z = zenoh.open(make_config(None, [sys.argv[1]], [], "peer"))
closest, shards = [], set()
s1 = z.declare_subscriber(keys.all_closest("two_arm"), lambda s: closest.append(decode(s.payload.to_bytes(), Closest)))
s2 = z.declare_subscriber(keys.all_distances("two_arm", "ur10"), lambda s: shards.add(decode(s.payload.to_bytes(), DistanceReport).shard))
time.sleep(4.0)
ur10 = [c for c in closest if c.robot == "ur10"]
print(json.dumps({"ur10": len(ur10), "complete": sum(c.complete for c in ur10), "ur5": sum(c.robot == "ur5" for c in closest), "shards": sorted(shards)}), flush=True)
import os
os._exit(0)
'''
    from conftest import ROOT

    out = subprocess.run([*on_b, sys.executable, "-c", watcher, router, str(ROOT)], capture_output=True, text=True, timeout=40)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["shards"] == ["0of2", "1of2"]
    assert got["ur5"] > 100 and got["ur10"] > 100
    assert got["complete"] > 0.5 * got["ur10"]
