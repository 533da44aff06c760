"""Who may speak: a cell deployed with mutual TLS and access control (deploy/zenoh/tls-*.json5, deploy/tls/make-certs.sh).
A session without a certificate of the cell's CA cannot join; one with a certificate of another identity cannot put an
override: the robot held stays held. The decider's identity with another instance makes the gateway hold: two deciders."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import threading
import time

import msgspec
import pytest
import zenoh

from conftest import ROOT, TWO_ARM, WAIT, free_port, keeping, wait_for
from protocol import keys
from protocol.messages import CellJoints, ControllerCommand, Override, SimTruth, encode
from services.common.cell import load_cell
from services.common.zenoh_io import make_config

MAKE_CERTS = ROOT / "deploy" / "tls" / "make-certs.sh"


def make_certs(out, *names) -> None:
    r = subprocess.run(["sh", str(MAKE_CERTS), str(out), *names], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    out = tmp_path_factory.mktemp("certs")
    make_certs(out)
    return out


def _held_cell(tmp_path):
    spec = importlib.util.spec_from_file_location("fuzz_services", ROOT / "bench" / "fuzz_services.py")
    fz = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fz)
    return fz.held_cell(TWO_ARM, tmp_path / "held.yaml")


def client(certs, identity: str | None, endpoint: str, ca=None):
    """A client session of the TLS cell as ``identity`` (None: no certificate at all, only the CA to check the router)."""
    if identity is not None:
        return zenoh.open(make_config(str(certs / f"{identity}.json5"), [endpoint], [], None))
    c = make_config(None, [endpoint], [], "client")
    c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca or certs / "ca.pem")))
    return zenoh.open(c)


def test_the_certificates_name_each_identity_and_the_router(certs, tmp_path):
    for ident in ("router", "gateway", "decider", "worker", "monitor"):
        text = subprocess.run(["openssl", "x509", "-in", str(certs / f"{ident}.pem"), "-noout", "-subject", "-ext", "subjectAltName"],
                              capture_output=True, text=True, check=True).stdout
        assert f"CN = {ident}" in text or f"CN={ident}" in text, text
    assert "IP Address:127.0.0.1" in subprocess.run(["openssl", "x509", "-in", str(certs / "router.pem"), "-noout", "-ext", "subjectAltName"],
                                                     capture_output=True, text=True, check=True).stdout
    conf = zenoh.Config.from_file(str(certs / "decider.json5"))
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")) == str(certs / "decider.pem")
    assert json.loads(conf.get_json("mode")) == "client"
    # the router's own addresses are the script's arguments
    other = tmp_path / "other"
    make_certs(other, "router.cell.example", "10.0.0.2")
    san = subprocess.run(["openssl", "x509", "-in", str(other / "router.pem"), "-noout", "-ext", "subjectAltName"], capture_output=True,
                         text=True, check=True).stdout
    assert "DNS:router.cell.example" in san and "IP Address:10.0.0.2" in san


def test_only_the_deciders_identity_reaches_the_gateway(spawn, certs, tmp_path):
    cell_path = _held_cell(tmp_path)
    cell = load_cell(str(cell_path))
    held = cell.robots[0].id
    endpoint = f"tls/127.0.0.1:{free_port()}"
    tcp = endpoint.replace("tls/", "tcp/")
    as_ = lambda ident: ["-c", certs / f"{ident}.json5", "--connect", endpoint]  # noqa: E731
    spawn(["router", "-c", certs / "router.json5", "--listen", endpoint, "--cell", cell_path], name="router").wait_output("serving cell", WAIT)

    # no certificate, a certificate of another CA, plain TCP: no session
    with pytest.raises(zenoh.ZError):
        client(certs, None, endpoint)
    stranger = tmp_path / "stranger"
    make_certs(stranger)
    with pytest.raises(zenoh.ZError):
        zenoh.open(make_config(str(stranger / "decider.json5"), [endpoint], [], None))
    with pytest.raises(zenoh.ZError):
        zenoh.open(make_config(None, [tcp], [], "client"))

    mon = client(certs, "monitor", endpoint)
    lock = threading.Lock()
    seen = {"commands": [], "overrides": [], "truth": [], "joints": []}

    def keep(cls, into):
        return keeping(cls, seen[into], lock)

    # watching from the start: the held robot is told HOLD once, when the gateway first decides
    subs = [mon.declare_subscriber(keys.all_commands(cell.name), keep(ControllerCommand, "commands")),
            mon.declare_subscriber(keys.all_overrides(cell.name), keep(Override, "overrides")),
            mon.declare_subscriber(keys.sim_truth(cell.name), keep(SimTruth, "truth")),
            mon.declare_subscriber(keys.joints(cell.name), keep(CellJoints, "joints"))]

    procs = {}
    for r in cell.robots:
        procs[r.id] = spawn(["worker", "two_arm", "--cell-from-network", "--robot", r.id, *as_("worker")], name=f"worker-{r.id}",
                            env={"CELLGUARD_CACHE": str(tmp_path / "cache")})
    procs["aggregator"] = spawn(["aggregator", cell_path, *as_("aggregator")], name="aggregator")
    procs["decider"] = spawn(["decider", cell_path, *as_("decider")], name="decider")
    for p in procs.values():
        p.wait_ready()
    port = free_port()
    procs["sim"] = spawn(["sim", cell_path, "--port", port, "--truth", "--start", "hold", *as_("sim")], name="sim")
    procs["sim"].wait_ready()
    procs["gateway"] = spawn(["gateway", cell_path, "--controller", f"127.0.0.1:{port}", *as_("gateway")], name="gateway")
    procs["gateway"].wait_ready()

    def wait(cond, what):
        def locked():
            with lock:
                return cond()

        wait_for(locked, what)

    def lie(session, n=150, decider=None):
        """Overrides of 1.0 for the held robot, each for the newest cycle, as the decider would name them."""
        pub = session.declare_publisher(keys.override(cell.name, held))
        for _ in range(n):
            with lock:
                cycle = max(j.cycle for j in seen["joints"])
                real = next(o for o in reversed(seen["overrides"]) if o.robot == held)
            fake = msgspec.structs.replace(real, cycle=cycle, value=1.0, hold=False, reason="clear", stamp_ns=time.time_ns(),
                                           decider=real.decider if decider is None else decider)
            pub.put(encode(fake))
            time.sleep(0.01)
        pub.undeclare()

    dec = None
    try:
        # the loop runs over TLS: the held robot held at contact, the other one released; a watcher sees it all
        wait(lambda: any(c.robot == held and c.hold for c in seen["commands"]), "the held robot's HOLD")
        wait(lambda: any(c.robot != held and not c.hold for c in seen["commands"]), "the other robot released")
        wait(lambda: len(seen["truth"]) > 10, "the simulator's truth")
        # a valid certificate of another identity: its overrides (even naming the real decider) never reach the gateway
        t0 = time.time_ns()
        # (before it, at start-up, the decider's deadline HOLD of a robot not yet heard of names cycle 0 before the
        # gateway's first cycle: refused as "future", which is the gateway's own check, not the forger's doing)
        before = len(procs["gateway"].output())
        lie(mon)
        time.sleep(0.5)
        gw_log = procs["gateway"].output()[before:]
        assert "rejected an override" not in gw_log and "two deciders" not in gw_log, gw_log[-2000:]
        with lock:
            mine = [c for c in seen["commands"] if c.robot == held]
            ticks = [t for m in seen["truth"] for t in m.ticks]
            q0 = ticks[0].robots[held]
            drift = max(max(abs(a - b) for a, b in zip(t.robots[held], q0)) for t in ticks)
        assert mine and all(c.hold for c in mine) and drift == 0.0
        assert [o for o in seen["overrides"] if o.robot == held and o.stamp_ns > t0 and not o.hold]  # it did put them
        # the decider's identity is let through; another instance of it is a second decider: every robot held
        dec = client(certs, "decider", endpoint)
        lie(dec, n=50, decider="intruder-1")
        procs["gateway"].wait_output("two deciders", WAIT)
        time.sleep(0.5)
        with lock:
            last = {c.robot: c for c in seen["commands"]}
        assert all(c.hold for c in last.values()), last
        assert all(p.alive() for p in procs.values())
    finally:
        for s in subs:
            s.undeclare()
        mon.close()
        if dec is not None:
            dec.close()
