"""Faults across hosts (network namespaces): a worker host's cable pulled and plugged back, the decider's host gone,
the router restarted, 5 ms of delay between hosts. Nothing is restarted but what the fault is about."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from conftest import ROOT, TWO_ARM, WAIT, free_port
from netns import Hosts

PORT = 7447


@pytest.fixture
def hosts():
    h = Hosts(["a", "b", "c"])
    yield h
    h.close()


def looping_cell(tmp_path: Path, policy: str | None = None, **policy_fields) -> Path:
    """two_arm with both programs looping (the loop runs as long as a test needs) and absolute mesh paths."""
    d = yaml.safe_load(Path(TWO_ARM).read_text())
    for r in d["robots"]:
        r["tool"]["mesh"] = str(Path(TWO_ARM).parent / r["tool"]["mesh"])
        r["program"]["loop"] = True
    if policy:
        d["policy"]["kind"] = policy
    d["policy"].update(policy_fields)
    p = tmp_path / "two_arm.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


class Events:
    """What tests/netwatch.py sees on one host, as dicts in arrival order, each stamped t (the machine's monotonic clock)."""

    def __init__(self, prefix: list[str], endpoint: str, cell: str, log: Path, mode: str = "peer"):
        self.items: list[dict] = []
        self.lock = threading.Lock()
        self._err = open(log, "w")
        self.p = subprocess.Popen([*prefix, sys.executable, str(ROOT / "tests" / "netwatch.py"), endpoint, cell, "--mode", mode], cwd=ROOT,
                                  stdout=subprocess.PIPE, stderr=self._err, text=True, start_new_session=True)
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()
        self.wait(lambda e: e["kind"] == "ready", what="the watcher")

    def _read(self):
        for line in self.p.stdout:
            try:
                e = json.loads(line)
            except ValueError:
                continue
            with self.lock:
                self.items.append(e)

    def of(self, kind: str, since: float = 0.0, **match) -> list[dict]:
        with self.lock:
            return [e for e in self.items if e["kind"] == kind and e["t"] >= since and all(e.get(k) == v for k, v in match.items())]

    def wait(self, pred, since: float = 0.0, timeout: float = WAIT, what: str = "an event") -> dict:
        end = time.monotonic() + timeout
        n = 0
        while time.monotonic() < end:
            with self.lock:
                new = self.items[n:]
                n = len(self.items)
            for e in new:
                if e["t"] >= since and pred(e):
                    return e
            if self.p.poll() is not None:
                break
            time.sleep(0.02)
        raise AssertionError(f"no {what} within {timeout} s")

    def close(self):
        import os
        import signal

        try:
            os.killpg(self.p.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        self.p.wait(10)
        self._err.close()


def start_cell(spawn, hosts: Hosts, cellfile: Path, place: dict[str, str], tmp_path: Path, worker_args=None) -> dict:
    """Router (serving the cell), workers, aggregator, decider, sim and gateway, each on the host ``place`` names
    (default a); services on another host than a fetch the cell from the network. Returns the processes by name."""
    a = hosts.addr["a"]
    router = f"tcp/{a}:{PORT}"
    on = lambda name: hosts.prefix(place.get(name, "a"))  # noqa: E731
    procs = {"router": spawn(["router", "--listen", router, "--cell", cellfile], name="router", prefix=hosts.prefix("a"))}
    procs["router"].wait_output("serving cell two_arm", timeout=WAIT)
    for rid in ("ur5", "ur10"):
        host = place.get(rid, "a")
        args = ["worker", cellfile if host == "a" else "two_arm", "--robot", rid, *(worker_args or {}).get(rid, ["--connect", router])]
        if host != "a":
            args += ["--cell-from-network"]
        procs[rid] = spawn(args, name=f"{host}-worker-{rid}", prefix=on(rid), cwd=tmp_path,
                           env={"CELLGUARD_CACHE": str(tmp_path / f"cache-{host}")})
    procs["aggregator"] = spawn(["aggregator", cellfile, "--connect", router], name="aggregator", prefix=on("aggregator"))
    procs["decider"] = spawn(["decider", cellfile, "--connect", router], name=f"{place.get('decider', 'a')}-decider", prefix=on("decider"))
    for name in ("ur5", "ur10", "aggregator", "decider"):
        procs[name].wait_ready()
    port = free_port()
    procs["sim"] = spawn(["sim", cellfile, "--port", port, "--start", "hold", "--connect", router], name="sim", prefix=hosts.prefix("a"))
    procs["sim"].wait_ready()
    procs["gateway"] = spawn(["gateway", cellfile, "--controller", f"127.0.0.1:{port}", "--connect", router], name="gateway",
                             prefix=hosts.prefix("a"))
    procs["gateway"].wait_ready()
    return procs


def stop_all(procs: dict) -> None:
    """SIGTERM to every service at once, then the router: each one's bounded Zenoh teardown overlaps the others'."""
    import os
    import signal

    services = [p for name, p in procs.items() if not name.startswith("router")]
    for p in services:
        if p.alive():
            os.killpg(p.p.pid, signal.SIGTERM)
    for p in services:
        p.stop()
    for name, p in procs.items():
        if name.startswith("router"):
            p.stop()


def running(ev: Events, robot: str, since: float = 0.0, what: str = "", timeout: float = WAIT) -> dict:
    """The robot's next complete Closest and then an Override that lets it move."""
    ev.wait(lambda e: e["kind"] == "Closest" and e["robot"] == robot and e["complete"], since=since, timeout=timeout,
            what=f"{robot} complete {what}")
    return ev.wait(lambda e: e["kind"] == "Override" and e["robot"] == robot and not e["hold"], since=since, timeout=timeout,
                   what=f"{robot} released {what}")


def test_a_worker_host_unplugged_holds_its_robot_and_heals_by_itself(spawn, hosts, tmp_path):
    cell = looping_cell(tmp_path)
    procs = start_cell(spawn, hosts, cell, {"ur10": "b"}, tmp_path)
    ev = Events(hosts.prefix("a"), f"tcp/{hosts.addr['a']}:{PORT}", "two_arm", tmp_path / "watch-a.log")
    try:
        running(ev, "ur10", what="before the cut")
        # unplugged for 2.5x Zenoh's lease (10 s): the sessions to host b end on both sides, and must come back on their own
        hosts.link("b", up=False)
        cut = time.monotonic()
        inc = ev.wait(lambda e: e["kind"] == "Closest" and e["robot"] == "ur10" and not e["complete"], since=cut, what="ur10 incomplete")
        hold = ev.wait(lambda e: e["kind"] == "Override" and e["robot"] == "ur10" and e["hold"] and e["reason"] == "incomplete", since=cut,
                       what="ur10 held for its missing shard")
        time.sleep(0.5)
        # what the controller was last told by then: HOLD (sent now, or already, e.g. while it waited for the other robot)
        cmd = [e for e in ev.of("ControllerCommand", robot="ur10") if e["t"] <= hold["t"] + 0.5][-1]
        assert cmd["hold"], cmd
        assert inc["missing"] == ["0of1"]
        # the aggregator's deadline is 4 cycles (40 ms) after the cycle was first heard of; the rest is this loaded machine
        assert hold["t"] - cut < 1.0, hold["t"] - cut
        time.sleep(25.0)  # well past the lease on both ends (an end still inside it when the cable is back keeps a half-open session)
        during = [e for e in ev.of("Override", since=hold["t"], robot="ur10")]
        assert during and all(e["hold"] for e in during)  # held all along, by every decision
        assert ev.of("Closest", since=cut + 2, robot="ur5", complete=True)  # the other robot's loop went on
        hosts.link("b", up=True)
        plugged = time.monotonic()
        # Zenoh retries the lost peers with a growing backoff: on a loaded machine that can take a while
        back = running(ev, "ur10", since=plugged, what="after the cable is back", timeout=3 * WAIT)
        assert all(p.alive() for p in procs.values()), {n: p.alive() for n, p in procs.items()}
        print(f"unplugged: ur10 incomplete after {1e3 * (inc['t'] - cut):.0f} ms, held (reason incomplete) after {1e3 * (hold['t'] - cut):.0f} ms; "
              f"released {back['t'] - plugged:.1f} s after the cable was back")
    finally:
        ev.close()
        stop_all(procs)


def test_the_deciders_host_gone_the_gateway_holds_by_its_own_deadline(spawn, hosts, tmp_path):
    cell = looping_cell(tmp_path)
    procs = start_cell(spawn, hosts, cell, {"decider": "c"}, tmp_path)
    ev = Events(hosts.prefix("a"), f"tcp/{hosts.addr['a']}:{PORT}", "two_arm", tmp_path / "watch-a.log")
    try:
        for rid in ("ur5", "ur10"):
            running(ev, rid, what="before the decider's host goes")
        hosts.link("c", up=False)
        gone = time.monotonic()
        held = {}
        for rid in ("ur5", "ur10"):
            # the gateway's own decision (no override of a recent cycle), not a decider's: a decider's HOLD still on
            # its way when the link went (CI on ae9907e: ur10's override of cycle 31 sent at cycle 34) may come first
            held[rid] = ev.wait(lambda e: e["kind"] == "ControllerCommand" and e["robot"] == rid and e["hold"]
                                and e["reason"] == "deadline" and e["override_cycle"] == -1, since=gone,
                                what=f"{rid} HOLD from the gateway on its own deadline")
            # its deadline: 5 cycles (50 ms) after the last override's joints; the rest is this loaded machine
            assert held[rid]["t"] - gone < 1.0
        assert not ev.of("Override", since=max(h["t"] for h in held.values()) + 0.5)  # nobody decides any more
        assert all(p.alive() for p in procs.values())
        print("decider's host gone: HOLD sent after " + ", ".join(f"{r} {1e3 * (h['t'] - gone):.0f} ms" for r, h in held.items()))
    finally:
        hosts.link("c", up=True)  # so that every service's teardown finds its peers
        ev.close()
        stop_all(procs)


def test_the_router_restarted_every_service_reconnects_and_the_loop_resumes(spawn, hosts, tmp_path):
    cell = looping_cell(tmp_path)
    procs = start_cell(spawn, hosts, cell, {"ur10": "b", "decider": "c"}, tmp_path)
    router = f"tcp/{hosts.addr['a']}:{PORT}"
    ev = Events(hosts.prefix("a"), router, "two_arm", tmp_path / "watch-a.log")
    try:
        for rid in ("ur5", "ur10"):
            running(ev, rid, what="before the router restarts")
        assert procs["router"].stop() == 0
        stopped = time.monotonic()
        time.sleep(2.0)
        procs["router2"] = spawn(["router", "--listen", router, "--cell", cell], name="router2", prefix=hosts.prefix("a"))
        procs["router2"].wait_output("serving cell two_arm", timeout=WAIT)
        restarted = time.monotonic()
        # through the new router only: a client session sees every service's token and the loop's messages
        seen = Events(hosts.prefix("b"), router, "two_arm", tmp_path / "watch-b-client.log", mode="client")
        try:
            services = ("gateway", "sim", "aggregator", "decider", "worker")
            for s in services:
                seen.wait(lambda e: e["kind"] == "alive" and e["up"] and f"/alive/{s}/" in e["key"], what=f"{s} through the new router")
            workers = {e["key"] for e in seen.of("alive") if "/alive/worker/" in e["key"]}
            assert len(workers) == 2, workers
            for rid in ("ur5", "ur10"):
                running(seen, rid, what="through the new router")
        finally:
            seen.close()
        # and the cell's own loop, watched from host a, decides both robots again
        for rid in ("ur5", "ur10"):
            running(ev, rid, since=restarted, what="after the router restarted")
        assert all(p.alive() for name, p in procs.items() if name != "router")
        print(f"router down for {restarted - stopped:.1f} s; decisions while it was down: "
              f"{len(ev.of('Override', since=stopped + 0.5)) - len(ev.of('Override', since=restarted))}")
    finally:
        ev.close()
        stop_all(procs)


RELAY = r'''
import socket, sys, threading, time, queue
listen, target, delay = sys.argv[1], sys.argv[2], float(sys.argv[3])
def addr(s):
    h, p = s.rsplit(":", 1)
    return h, int(p)
def pump(src, dst):
    q = queue.Queue()
    def reader():
        while True:
            try:
                data = src.recv(65536)
            except OSError:
                data = b""
            q.put((time.monotonic() + delay, data))
            if not data:
                return
    threading.Thread(target=reader, daemon=True).start()
    while True:
        due, data = q.get()
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        if not data:
            try:
                dst.shutdown(socket.SHUT_WR)
            except OSError:
                pass
            return
        try:
            dst.sendall(data)
        except OSError:
            return
srv = socket.create_server(addr(listen))
print("relay ready", flush=True)
while True:
    c, _ = srv.accept()
    u = socket.create_connection(addr(target))
    for s in (c, u):
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    threading.Thread(target=pump, args=(c, u), daemon=True).start()
    threading.Thread(target=pump, args=(u, c), daemon=True).start()
'''


def test_five_ms_between_hosts_the_loop_runs_and_the_latency_shows_it(spawn, hosts, tmp_path):
    """Host b reaches the cell only through a relay that holds every byte 5 ms each way (tc netem is not in this kernel)."""
    # d_bar low, so that the motion-dependent zone is not floored at it and shows what the delay adds
    cell = looping_cell(tmp_path, policy="adaptive", d_bar=0.03)
    a = hosts.addr["a"]
    relay_at = f"{a}:7500"
    relay = tmp_path / "relay.py"
    relay.write_text(RELAY)
    rl = open(tmp_path / "relay.log", "w")
    r = subprocess.Popen([*hosts.prefix("a"), sys.executable, str(relay), relay_at, f"{a}:{PORT}", "0.005"], stdout=rl, stderr=subprocess.STDOUT,
                         start_new_session=True)
    try:
        end = time.monotonic() + WAIT
        while "relay ready" not in (tmp_path / "relay.log").read_text():
            assert r.poll() is None and time.monotonic() < end
            time.sleep(0.05)
        # a client: every sample to and from it goes through its one connection, the relay's
        procs = start_cell(spawn, hosts, cell, {"ur10": "b"}, tmp_path,
                           worker_args={"ur10": ["--mode", "client", "--connect", f"tcp/{relay_at}"]})
        ev = Events(hosts.prefix("a"), f"tcp/{a}:{PORT}", "two_arm", tmp_path / "watch-a.log")
        try:
            for rid in ("ur5", "ur10"):
                running(ev, rid, what="with the delay")
            t0 = time.monotonic()
            time.sleep(8.0)
            joints = {(e["robot"], e["cycle"]): e["t"] for e in ev.of("JointState", since=t0)}
            lat = {rid: [1e3 * (e["t"] - joints[(rid, e["cycle"])]) for e in ev.of("Override", since=t0, robot=rid)
                         if e["reason"] != "deadline" and (rid, e["cycle"]) in joints] for rid in ("ur5", "ur10")}
            closest = {rid: ev.of("Closest", since=t0, robot=rid) for rid in ("ur5", "ur10")}
            # the loop keeps running: nearly every cycle of the delayed robot is complete and decided
            assert len(closest["ur10"]) > 400 and sum(c["complete"] for c in closest["ur10"]) > 0.9 * len(closest["ur10"])
            assert len(lat["ur10"]) > 400
            med = {rid: statistics.median(v) for rid, v in lat.items()}
            # joints out to host b and its report back: two crossings of 5 ms more than the robot decided on host a
            assert med["ur10"] - med["ur5"] >= 8.0, med
            assert all(p.alive() for p in procs.values())
            # the motion-dependent zone grows with it: the data's age (>= two 5 ms crossings) adds to the reaction time
            from services.common.cell import load_cell
            from services.decider.core import braking_d_max

            c = load_cell(cell)
            p_, r10 = c.policy, c.robot("ur10")

            def zone_growth() -> list[float]:
                speed = {e["cycle"]: e["link_speed"] for e in ev.of("Closest", since=t0, robot="ur10") if e["complete"]}
                grown = []
                for e in ev.of("Override", since=t0, robot="ur10"):
                    v = speed.get(e["cycle"])
                    if v is None or e["hold"] or e["reason"] == "deadline":
                        continue
                    base = braking_d_max(v, r10.brake_decel, r10.brake_jerk, p_.reaction_time, p_.cushion, p_.d_bar, p_.d_max)
                    if p_.d_bar < base and e["d_max"] < p_.d_max:
                        grown.append((e["d_max"] - base) / v)
                return grown

            # only cycles that move fast enough for the zone to exceed d_bar, and not so fast that it is capped at d_max,
            # show it: a loaded machine that slows the program may need longer to see enough of them
            end = time.monotonic() + 40.0
            while len(grown := zone_growth()) <= 20 and time.monotonic() < end:
                time.sleep(1.0)
            assert len(grown) > 20, len(grown)
            assert statistics.median(grown) >= 0.008, statistics.median(grown)  # seconds of extra reaction in the zone
            print(f"joints -> override at host a, median: ur5 {med['ur5']:.2f} ms (local), ur10 {med['ur10']:.2f} ms (through 5 ms each way);"
                  f" zone grown by {1e3 * statistics.median(grown):.1f} ms of travel")
        finally:
            ev.close()
            stop_all(procs)
    finally:
        import os
        import signal

        os.killpg(r.pid, signal.SIGTERM)
        r.wait(10)
        rl.close()
