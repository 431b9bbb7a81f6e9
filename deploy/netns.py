"""`formation run --netns`: every process on a host of its own, as network namespaces on one machine.

Each process (router, recorder, world, every robot) runs in its own namespace (`ip netns exec`), linked to
one bridge in the launcher's namespace by a veth pair, with an address on a private /24. The processes
reach each other only over those links, as across hosts: the router listens on its namespace's address
and every other process connects to it there. The fault `link-down robot=ID at=T for=S` sets that
robot's veth down and, S simulated seconds later, up again. Needs root and iproute2; the namespaces,
veths and bridge are removed when the run ends (a launcher killed by SIGKILL leaves them: remove them
with `ip netns delete fm<tag>-...` and `ip link delete fmb<tag>`).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass, field

from formation.protocol.errors import ScenarioError


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


@dataclass
class Namespaces:
    """The namespaces of one run; `tag` keeps names unique per launcher (interface names have 15 bytes)."""

    tag: str = field(default_factory=lambda: f"{os.getpid() % 100000}")
    subnet: str = field(default_factory=lambda: f"10.213.{os.getpid() % 250}")
    hosts: dict[str, int] = field(default_factory=dict)
    """Process name -> its host number on the subnet (the bridge is .1)."""

    @property
    def bridge(self) -> str:
        return f"fmb{self.tag}"

    def namespace(self, name: str) -> str:
        return f"fm{self.tag}-{self.hosts[name]}"

    def veth(self, name: str) -> str:
        return f"fmv{self.tag}.{self.hosts[name]}"

    def address(self, name: str) -> str:
        return f"{self.subnet}.{self.hosts[name]}"

    def prefix(self, name: str) -> list[str]:
        """The command prefix that runs a program in that process's namespace."""
        return ["ip", "netns", "exec", self.namespace(name)]

    @staticmethod
    def check() -> None:
        """Refuse, as bad input (exit 2), where namespaces cannot be made: not root, no iproute2."""
        if shutil.which("ip") is None:
            raise ScenarioError("--netns", "ip", "needs iproute2's `ip` command (apt-get install iproute2)")
        if os.geteuid() != 0:
            raise ScenarioError("--netns", "", "network namespaces need root (run as root, or leave --netns out)")
        probe = f"fmprobe{os.getpid() % 100000}"
        done = _ip("netns", "add", probe, check=False)
        if done.returncode != 0:
            raise ScenarioError("--netns", "", f"cannot create a network namespace: {done.stderr.strip()}")
        _ip("netns", "delete", probe, check=False)

    def create(self, names: list[str]) -> None:
        """Make the bridge, then one namespace and veth pair per process."""
        if len(names) > 250:
            raise ScenarioError("--netns", str(len(names)), "at most 250 processes fit the /24 of a run")
        _ip("link", "add", self.bridge, "type", "bridge")
        _ip("addr", "add", f"{self.subnet}.1/24", "dev", self.bridge)
        _ip("link", "set", self.bridge, "up")
        for number, name in enumerate(names, start=2):
            self.hosts[name] = number
            ns, veth, inner = self.namespace(name), self.veth(name), f"fmi{self.tag}.{number}"
            _ip("netns", "add", ns)
            _ip("link", "add", veth, "type", "veth", "peer", "name", inner)
            _ip("link", "set", inner, "netns", ns)
            _ip("link", "set", veth, "master", self.bridge)
            _ip("link", "set", veth, "up")
            _ip("-n", ns, "addr", "add", f"{self.address(name)}/24", "dev", inner)
            _ip("-n", ns, "link", "set", inner, "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def set_link(self, name: str, up: bool) -> None:
        _ip("link", "set", self.veth(name), "up" if up else "down")

    def close(self) -> None:
        """Remove everything `create` made (a namespace takes its veth pair with it)."""
        for name in list(self.hosts):
            _ip("netns", "delete", self.namespace(name), check=False)
        _ip("link", "delete", self.bridge, check=False)
        self.hosts.clear()
