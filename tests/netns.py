"""Linux network namespaces as hosts for the deployment tests: one bridge in the first
namespace, a veth from every other namespace to it, addresses 10.<n>.0.<i>/24 (no route
out, nothing in the test's own namespace touched). Removed on close, even half made."""

from __future__ import annotations

import random
import shutil
import subprocess


def _ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if r.returncode != 0:
        raise OSError(f"ip {' '.join(args)}: {r.stderr.strip()}")


def netns_unavailable() -> str | None:
    """Why the namespace tests cannot run here (None: they can)."""
    if shutil.which("ip") is None:
        return "iproute2 (ip) is not installed"
    name = f"acprobe{random.getrandbits(24):06x}"
    try:
        _ip("netns", "add", name)
    except OSError as err:
        return f"ip netns is not permitted here ({err})"
    subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)
    return None


class Hosts:
    """``names`` as hosts on one LAN: ``addr[name]`` is its address, ``exec(name)`` the
    command prefix that runs a program there."""

    def __init__(self, names: list[str]) -> None:
        tag = f"{random.getrandbits(20):05x}"
        self.ns = {n: f"ac{tag}-{n}" for n in names}
        net = 10 + random.getrandbits(7)
        self.addr = {n: f"10.{net}.0.{i + 1}" for i, n in enumerate(names)}
        self.made: list[str] = []
        try:
            for n in names:
                _ip("netns", "add", self.ns[n])
                self.made.append(self.ns[n])
                _ip("-n", self.ns[n], "link", "set", "lo", "up")
            hub = self.ns[names[0]]
            _ip("-n", hub, "link", "add", "br0", "type", "bridge")
            _ip("-n", hub, "link", "set", "br0", "up")
            _ip("-n", hub, "addr", "add", f"{self.addr[names[0]]}/24", "dev", "br0")
            for i, n in enumerate(names[1:], 1):
                _ip("-n", self.ns[n], "link", "add", "eth0", "type", "veth", "peer", "name", f"p{i}", "netns", hub)
                _ip("-n", hub, "link", "set", f"p{i}", "master", "br0", "up")
                _ip("-n", self.ns[n], "addr", "add", f"{self.addr[n]}/24", "dev", "eth0")
                _ip("-n", self.ns[n], "link", "set", "eth0", "up")
        except BaseException:
            self.close()
            raise

    def exec(self, name: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[name]]

    def close(self) -> None:
        for ns in reversed(self.made):  # a namespace's veth ends go with it
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)
        self.made.clear()
