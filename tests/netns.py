"""Hosts on one machine: network namespaces joined by a bridge, made and removed by a test.

:func:`cell_network` makes one namespace per host name, each with a veth link to a bridge in
the first one, addresses ``10.<subnet>.0.<k>/24`` (the first host has ``.1``), and the test's
own (root) namespace joined as ``.254``; every namespace, link and bridge is removed on leaving,
also when the test fails. Needs root and ``ip``; :func:`skip_reason` says why not otherwise.
Nothing here reaches anything but these namespaces.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
from collections.abc import Iterator, Sequence
from dataclasses import dataclass


def skip_reason() -> str:
    """Why the network-namespace tests cannot run here, or ``""``."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"aapf_probe_{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` is not permitted here: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return ""


def _ip(*args: str, namespace: str | None = None) -> None:
    command = ["ip", *(["-n", namespace] if namespace else []), *args]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)}: {done.stderr.strip()}")


@dataclass(frozen=True)
class CellNetwork:
    """Host name -> namespace and address; the test's own address."""

    namespaces: dict[str, str]
    addresses: dict[str, str]
    own_address: str

    def prefix(self, host: str) -> list[str]:
        """The command prefix that runs a process on ``host``."""
        return ["ip", "netns", "exec", self.namespaces[host]]


@contextlib.contextmanager
def cell_network(hosts: Sequence[str], subnet: int | None = None) -> Iterator[CellNetwork]:
    tag = f"{os.getpid() % 100000}"
    subnet = subnet if subnet is not None else 100 + os.getpid() % 100
    namespaces = {host: f"aapf{tag}_{host}" for host in hosts}
    addresses = {host: f"10.{subnet}.0.{k + 1}" for k, host in enumerate(hosts)}
    hub = namespaces[hosts[0]]
    root_link = f"aapf{tag}t"
    made: list[str] = []
    try:
        for namespace in namespaces.values():
            _ip("netns", "add", namespace)
            made.append(namespace)
            _ip("link", "set", "lo", "up", namespace=namespace)
        _ip("link", "add", "br0", "type", "bridge", namespace=hub)
        _ip("link", "set", "br0", "up", namespace=hub)
        _ip("addr", "add", f"{addresses[hosts[0]]}/24", "dev", "br0", namespace=hub)
        for k, host in enumerate(hosts[1:], start=1):
            inside, outside = f"v{k}h", f"v{k}b"
            _ip("link", "add", inside, "type", "veth", "peer", "name", outside, namespace=hub)
            _ip("link", "set", inside, "netns", namespaces[host], namespace=hub)
            _ip("link", "set", outside, "master", "br0", "up", namespace=hub)
            _ip("addr", "add", f"{addresses[host]}/24", "dev", inside, namespace=namespaces[host])
            _ip("link", "set", inside, "up", namespace=namespaces[host])
        # The test itself (root namespace) joins the bridge too.
        _ip("link", "add", root_link, "type", "veth", "peer", "name", "vtb")
        _ip("link", "set", "vtb", "netns", hub)
        _ip("link", "set", "vtb", "master", "br0", "up", namespace=hub)
        own = f"10.{subnet}.0.254"
        _ip("addr", "add", f"{own}/24", "dev", root_link)
        _ip("link", "set", root_link, "up")
        yield CellNetwork(namespaces, addresses, own)
    finally:
        subprocess.run(["ip", "link", "del", root_link], capture_output=True)
        for namespace in made:
            subprocess.run(["ip", "netns", "del", namespace], capture_output=True)
