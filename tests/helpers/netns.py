"""Test hosts on one machine: network namespaces joined by veth pairs to a bridge in a namespace of its own, each
host with its own address and (through ``unshare --uts``) its own host name; the test's own namespace joins the same
bridge to talk to them. Addresses come from 198.18.0.0/15, the range set aside for network tests (RFC 2544), so they
shadow no real network; everything is removed on ``close``."""

from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@dataclass
class Host:
    name: str
    namespace: str
    address: str

    def prefix(self) -> list[str]:
        """Run a command on this host: its network namespace, its own host name."""
        return ["ip", "netns", "exec", self.namespace, "unshare", "--uts", "sh", "-c",
                f'hostname {self.name} && exec "$@"', "sh"]


class Lan:
    """A bridge with hosts on 198.18.<subnet>.0/24; the test's namespace is .254."""

    def __init__(self, subnet: int | None = None) -> None:
        self.tag = f"g{os.getpid() % 10000}"
        self.subnet = subnet if subnet is not None else 1 + os.getpid() % 250
        self.switch = f"{self.tag}-sw"
        self.hosts: list[Host] = []
        self._root_link = f"{self.tag}r"
        ip("netns", "add", self.switch)
        try:
            ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
            ip("-n", self.switch, "link", "set", "br0", "up")
            self._plug(self._root_link)
            ip("addr", "add", f"198.18.{self.subnet}.254/24", "dev", self._root_link)
            ip("link", "set", self._root_link, "up")
        except Exception:
            self.close()
            raise

    def _plug(self, link: str) -> None:
        """A veth pair ``link`` (left where it is made) / ``link + 'p'`` (on the bridge)."""
        ip("link", "add", link, "type", "veth", "peer", "name", link + "p")
        ip("link", "set", link + "p", "netns", self.switch)
        ip("-n", self.switch, "link", "set", link + "p", "master", "br0", "up")

    def add(self, name: str) -> Host:
        """A new host, addressed .1, .2, ... in the order made."""
        host = Host(name, f"{self.tag}-{name}", f"198.18.{self.subnet}.{len(self.hosts) + 1}")
        link = f"{self.tag}h{len(self.hosts)}"
        ip("netns", "add", host.namespace)
        self.hosts.append(host)
        self._plug(link)
        ip("link", "set", link, "netns", host.namespace)
        ip("-n", host.namespace, "addr", "add", f"{host.address}/24", "dev", link)
        ip("-n", host.namespace, "link", "set", link, "up")
        ip("-n", host.namespace, "link", "set", "lo", "up")
        return host

    def close(self) -> None:
        """Delete the namespaces (their veth ends go with them, and so do the pairs)."""
        for namespace in [h.namespace for h in self.hosts] + [self.switch]:
            subprocess.run(["ip", "netns", "del", namespace], capture_output=True)
        subprocess.run(["ip", "link", "del", self._root_link], capture_output=True)

    def __enter__(self) -> Lan:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
