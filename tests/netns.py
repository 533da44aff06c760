"""Network namespaces as hosts for tests: each gets a veth to a shared bridge and an address on 10.231.N.0/24."""

from __future__ import annotations

import os
import subprocess
import uuid


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, text=True)


class Hosts:
    """Hosts named like 'a', 'b' as namespaces joined by a bridge in the root namespace."""

    def __init__(self, names: list[str]):
        if os.geteuid() != 0:
            raise RuntimeError("network-namespace tests need root (ip netns)")
        tag = uuid.uuid4().hex[:6]
        self.net = 100 + int(tag, 16) % 150
        self.bridge = f"cgbr{tag}"
        self.ns: dict[str, str] = {}
        self.addr: dict[str, str] = {}
        self.veth: dict[str, str] = {}  # host -> its veth end on the bridge (root namespace)
        sh("ip", "link", "add", self.bridge, "type", "bridge")
        sh("ip", "link", "set", self.bridge, "up")
        for i, name in enumerate(names, start=1):
            ns = f"cg{tag}{name}"
            veth, peer = f"cg{tag}{name}h", f"cg{tag}{name}n"
            sh("ip", "netns", "add", ns)
            sh("ip", "link", "add", veth, "type", "veth", "peer", "name", peer)
            sh("ip", "link", "set", peer, "netns", ns)
            sh("ip", "link", "set", veth, "master", self.bridge)
            sh("ip", "link", "set", veth, "up")
            addr = f"10.231.{self.net}.{i}"
            sh("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", peer)
            sh("ip", "-n", ns, "link", "set", peer, "up")
            sh("ip", "-n", ns, "link", "set", "lo", "up")
            self.ns[name], self.addr[name], self.veth[name] = ns, addr, veth

    def link(self, host: str, up: bool) -> None:
        """Plug or unplug ``host``'s cable: its veth on the bridge side goes up or down (the host sees no carrier)."""
        sh("ip", "link", "set", self.veth[host], "up" if up else "down")

    def prefix(self, host: str) -> list[str]:
        """Command prefix that runs a program on ``host``."""
        return ["ip", "netns", "exec", self.ns[host]]

    def close(self) -> None:
        for ns in self.ns.values():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        subprocess.run(["ip", "link", "del", self.bridge], capture_output=True)
