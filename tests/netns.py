"""Hosts on one machine: network namespaces joined by a bridge, made and removed by a test.

:func:`cell_network` makes one namespace per host name, each with a veth link to a bridge in
the first one, addresses ``10.<subnet>.0.<k>/24`` (the first host has ``.1``), and the test's
own (root) namespace joined as ``.254``; every namespace, link and bridge is removed on leaving,
also when the test fails. Needs root and ``ip``; :func:`skip_reason` says why not otherwise.
Nothing here reaches anything but these namespaces: the subnet is one that no route or address
of the machine already covers, so no packet meant for a test host can leave by another link.

A test run that was killed (SIGKILL, a CI timeout) cannot remove what it made: its namespaces
and root link stay, with a route to their subnet that would capture the next run's packets if
it chose the same one. :func:`cell_network` first removes what runs no longer alive left
(names carry the pid that made them), and never reuses a subnet that is still routed.
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import re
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


OWNED = re.compile(r"^aapf(\d+)_")
"""A namespace this module made, and the pid of the test process that made it."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale() -> list[str]:
    """Remove the namespaces (and with them their links) of test runs no longer alive."""
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    removed = []
    for line in listed.splitlines():
        name = line.split()[0] if line.split() else ""
        owner = OWNED.match(name)
        if owner and int(owner.group(1)) != os.getpid() and not _alive(int(owner.group(1))):
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
            subprocess.run(["ip", "link", "del", f"aapf{owner.group(1)}t"], capture_output=True)
            removed.append(name)
    return removed


def routed_networks() -> list[ipaddress.IPv4Network]:
    """Every IPv4 network a route (any table) or an address of this namespace covers, but the
    default route."""
    networks = []
    routes = subprocess.run(
        ["ip", "-4", "route", "show", "table", "all"], capture_output=True, text=True
    ).stdout
    for line in routes.splitlines():
        words = line.split()
        if words and words[0] in ("broadcast", "local", "unicast", "multicast"):
            words = words[1:]
        if words and words[0] != "default":
            with contextlib.suppress(ValueError):
                networks.append(ipaddress.IPv4Network(words[0], strict=False))
    addresses = subprocess.run(["ip", "-4", "-o", "addr"], capture_output=True, text=True).stdout
    for found in re.findall(r"inet (\S+)", addresses):
        networks.append(ipaddress.IPv4Interface(found).network)
    return networks


def free_subnet(start: int, taken: Sequence[ipaddress.IPv4Network] | None = None) -> int:
    """The first ``N`` in 100..199 (from ``start``, wrapping) whose ``10.N.0.0/24`` overlaps no
    network in ``taken`` (by default, what this machine routes)."""
    taken = routed_networks() if taken is None else taken
    for k in range(100):
        candidate = 100 + (start - 100 + k) % 100
        if not any(ipaddress.IPv4Network(f"10.{candidate}.0.0/24").overlaps(n) for n in taken):
            return candidate
    raise RuntimeError(f"every subnet 10.100-199.0.0/24 is routed here: {sorted(set(taken))}")


@contextlib.contextmanager
def cell_network(hosts: Sequence[str], subnet: int | None = None) -> Iterator[CellNetwork]:
    remove_stale()
    tag = f"{os.getpid()}"
    subnet = subnet if subnet is not None else free_subnet(100 + os.getpid() % 100)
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
        _ip("link", "add", root_link, "type", "veth", "peer", "name", f"{root_link}b")
        _ip("link", "set", f"{root_link}b", "netns", hub)
        _ip("link", "set", f"{root_link}b", "master", "br0", "up", namespace=hub)
        own = f"10.{subnet}.0.254"
        _ip("addr", "add", f"{own}/24", "dev", root_link)
        _ip("link", "set", root_link, "up")
        yield CellNetwork(namespaces, addresses, own)
    finally:
        subprocess.run(["ip", "link", "del", root_link], capture_output=True)
        for namespace in made:
            subprocess.run(["ip", "netns", "del", namespace], capture_output=True)


def drop_at_random(namespace: str, probability: float) -> None:
    """Drop that fraction of the packets into and out of ``namespace``, at random (iptables'
    ``statistic`` match; this kernel has no ``netem`` qdisc). Removed with the namespace."""
    for chain in ("INPUT", "OUTPUT"):
        command = [
            "ip",
            "netns",
            "exec",
            namespace,
            "iptables",
            "-A",
            chain,
            "-m",
            "statistic",
            "--mode",
            "random",
            "--probability",
            str(probability),
            "-j",
            "DROP",
        ]
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(command)}: {done.stderr.strip()}")


@contextlib.contextmanager
def delayed_link(
    listen: tuple[str, int], target: tuple[str, int], delay: float
) -> Iterator[list[int]]:
    """A TCP relay from ``listen`` to ``target`` that holds every chunk ``delay`` seconds in
    each direction, in order (this kernel has no ``netem`` qdisc to delay a link). Yields the
    count of chunks relayed per direction (to the target, back); closed on leaving."""
    import queue
    import socket
    import threading
    import time

    server = socket.create_server(listen)
    server.settimeout(0.2)
    stop = threading.Event()
    relayed = [0, 0]
    threads: list[threading.Thread] = []
    sockets: list[socket.socket] = []

    def pump(source: socket.socket, sink: socket.socket, direction: int) -> None:
        held: queue.Queue[tuple[float, bytes] | None] = queue.Queue()

        def send() -> None:
            while (item := held.get()) is not None:
                due, data = item
                time.sleep(max(0.0, due - time.monotonic()))
                try:
                    sink.sendall(data)
                except OSError:
                    break
            with contextlib.suppress(OSError):
                sink.shutdown(socket.SHUT_WR)

        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        while not stop.is_set():
            try:
                data = source.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            relayed[direction] += 1
            held.put((time.monotonic() + delay, data))
        held.put(None)
        sender.join(timeout=2.0)

    def accept() -> None:
        while not stop.is_set():
            try:
                client, _ = server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            upstream = socket.create_connection(target, timeout=5.0)
            sockets.extend((client, upstream))
            for sock in (client, upstream):
                sock.settimeout(0.2)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            for source, sink, direction in ((client, upstream, 0), (upstream, client, 1)):
                thread = threading.Thread(target=pump, args=(source, sink, direction), daemon=True)
                thread.start()
                threads.append(thread)

    acceptor = threading.Thread(target=accept, daemon=True)
    acceptor.start()
    try:
        yield relayed
    finally:
        stop.set()
        acceptor.join(timeout=2.0)
        server.close()
        for thread in threads:
            thread.join(timeout=2.0)
        for sock in sockets:
            sock.close()


def dropped(namespace: str) -> int:
    """Packets :func:`drop_at_random` dropped in ``namespace`` so far."""
    done = subprocess.run(
        ["ip", "netns", "exec", namespace, "iptables", "-L", "-v", "-n", "-x"],
        capture_output=True,
        text=True,
        check=True,
    )
    return sum(int(line.split()[0]) for line in done.stdout.splitlines() if "DROP" in line)
