"""The test network of the multi-host tests: what a killed run left behind is removed, and a
subnet the machine already routes is never taken (its packets would leave by the other link)."""

from __future__ import annotations

import ipaddress
import os
import socket
import subprocess
import sys

import pytest
from netns import cell_network, free_subnet, remove_stale, routed_networks, skip_reason

NETNS_SKIP = skip_reason()


def test_a_subnet_overlapping_any_routed_network_is_never_chosen():
    taken = [
        ipaddress.IPv4Network("10.150.0.0/24"),
        ipaddress.IPv4Network("10.151.0.0/16"),
        ipaddress.IPv4Network("10.152.0.128/25"),
    ]
    assert free_subnet(150, taken) == 153
    assert free_subnet(199, [ipaddress.IPv4Network("10.199.0.0/24")]) == 100  # wraps
    with pytest.raises(RuntimeError, match="every subnet"):
        free_subnet(120, [ipaddress.IPv4Network("10.0.0.0/8")])


def dead_pid() -> int:
    """A pid that no process has now (a child that has exited and been reaped)."""
    child = subprocess.Popen(["true"])
    child.wait()
    return child.pid


@pytest.mark.skipif(bool(NETNS_SKIP), reason=NETNS_SKIP or "-")
def test_what_a_killed_run_left_is_removed_and_its_subnet_not_reused():
    """A run killed without its clean-up leaves a namespace and a root link with a route to its
    subnet. The next cell removes the namespace of the dead run, and never picks a subnet that
    a live link still routes: a client in the root namespace reaches a server in the cell."""
    pid = dead_pid()
    stale = f"aapf{pid}_router"
    start = 100 + os.getpid() % 100  # the subnet the next cell would try first
    squatter = f"aapfsq{os.getpid() % 10000}"
    try:
        subprocess.run(["ip", "netns", "add", stale], check=True)
        subprocess.run(
            ["ip", "link", "add", squatter, "type", "veth", "peer", "name", f"{squatter}p"],
            check=True,
        )
        subprocess.run(["ip", "addr", "add", f"10.{start}.0.254/24", "dev", squatter], check=True)
        subprocess.run(["ip", "link", "set", squatter, "up"], check=True)
        assert ipaddress.IPv4Network(f"10.{start}.0.0/24") in routed_networks()
        with cell_network(["hub", "other"]) as network:
            listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
            assert stale not in listed.stdout
            assert not network.addresses["hub"].startswith(f"10.{start}.")
            server = subprocess.Popen(
                [
                    *network.prefix("hub"),
                    sys.executable,
                    "-c",
                    "import socket;s=socket.create_server(('0.0.0.0',47001));"
                    "print('up',flush=True);c,_=s.accept();c.sendall(b'hub')",
                ],
                stdout=subprocess.PIPE,
            )
            try:
                assert server.stdout is not None and server.stdout.readline() == b"up\n"
                with socket.create_connection((network.addresses["hub"], 47001), 10) as c:
                    assert c.recv(3) == b"hub"
            finally:
                server.kill()
                server.wait()
    finally:
        subprocess.run(["ip", "link", "del", squatter], capture_output=True)
        subprocess.run(["ip", "netns", "del", stale], capture_output=True)
    assert remove_stale() == []
