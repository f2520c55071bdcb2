"""Several test hosts on one machine: network namespaces, a bridge, nftables.

Usage (root and ``ip`` needed; ``nft`` for packet loss)::

    from netns import hosts, netns_unavailable

    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    with hosts(["a", "b", "c"]) as net:
        router = net.popen("a", [sys.executable, "-m", "swarm.deploy.router",
                                 "--listen", net.endpoint("a", 7447)])
        net.wait_tcp("a", 7447)
        world = net.popen("b", ["swarm", "world", "paper-complete",
                                "--connect", net.endpoint("a", 7447), "--run", "x",
                                "--out", str(tmp_path / "x")], stdout=subprocess.PIPE)
        net.drop_packets("b", 0.10)       # 10 % of b's packets, both directions
        ...
        net.heal("b")                     # or net.drop_packets("b", 0)
    # every process killed, every namespace (and with it every veth, the
    # bridge and every nft table) deleted, also when the body raised

Topology: one namespace ``<prefix>br`` holding a bridge ``br0``, and one
namespace ``<prefix><name>`` per host with an interface ``eth0`` (a veth whose
peer is a port of the bridge) addressed ``10.213.0.<index+1>/24`` and ``lo``
up.  Nothing is created in the root namespace (both veth ends are created
directly inside their namespaces) and no host has a default route, so
traffic can only go between the test's own hosts.

``<prefix>`` is ``swnt<pid>-``: unique to this process, and
:func:`cleanup_leftovers` (run on entry) removes the namespaces of earlier
test processes that are no longer alive, after killing what still ran in
them.  Everything is idempotent: cleanup may run twice, a missing namespace
is not an error.

Packet loss: :meth:`Hosts.drop_packets` installs, inside the host's
namespace, an nftables table ``swnt_drop`` with ``numgen random mod 10000 <
P drop`` on ``eth0`` (output and/or input hooks) and a counter;
:meth:`Hosts.dropped` reads it.  (This kernel has no netem.)
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from typing import Iterator

log = logging.getLogger(__name__)

BASE_PREFIX = "swnt"
SUBNET = "10.213.0"
NFT_TABLE = "swnt_drop"
_NAME = re.compile(r"^[a-z][a-z0-9]{0,7}$")


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check,
                          timeout=30)


def netns_unavailable() -> str | None:
    """Why network namespaces cannot be used here, or None if they can."""
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    probe = f"{BASE_PREFIX}{os.getpid()}-probe"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"`ip netns add` failed: {r.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


def nft_unavailable() -> str | None:
    """Why nftables cannot be used, or None."""
    if shutil.which("nft") is None:
        return "nft is not installed (apt-get install -y nftables)"
    return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def list_namespaces(prefix: str = BASE_PREFIX) -> list[str]:
    """Names of the network namespaces starting with ``prefix``."""
    r = _ip("netns", "list", check=False)
    names = [line.split()[0] for line in r.stdout.splitlines() if line.strip()]
    return [n for n in names if n.startswith(prefix)]


def _kill_namespace_processes(ns: str) -> None:
    r = _ip("netns", "pids", ns, check=False)
    for pid in (int(p) for p in r.stdout.split() if p.isdigit()):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def delete_namespace(ns: str) -> None:
    """Kill what runs in ``ns`` and delete it (its veths, bridge and nft
    tables go with it).  No error if it does not exist."""
    if ns not in list_namespaces(ns):
        return
    _kill_namespace_processes(ns)
    r = _ip("netns", "del", ns, check=False)
    if r.returncode != 0 and ns in list_namespaces(ns):
        log.warning("could not delete netns %s: %s", ns, r.stderr.strip())


def cleanup_leftovers() -> list[str]:
    """Delete namespaces left by dead test processes (``swnt<pid>-…``)."""
    removed = []
    for ns in list_namespaces(BASE_PREFIX):
        m = re.match(rf"^{BASE_PREFIX}(\d+)-", ns)
        if m and not _pid_alive(int(m.group(1))):
            delete_namespace(ns)
            removed.append(ns)
    if removed:
        log.info("removed leftover namespaces %s", removed)
    return removed


def leftovers(prefix: str) -> dict[str, list[str]]:
    """What still exists with ``prefix``: namespaces, root-ns links, root-ns
    nft tables (the latter two should never exist: nothing goes there)."""
    links = [ln.split(":")[1].strip().split("@")[0]
             for ln in _ip("-o", "link", "show", check=False).stdout.splitlines()
             if ":" in ln]
    tables: list[str] = []
    if shutil.which("nft"):
        out = subprocess.run(["nft", "list", "tables"], capture_output=True, text=True).stdout
        tables = [t.split()[-1] for t in out.splitlines() if t.strip()]
    return {"namespaces": list_namespaces(prefix),
            "links": [ln for ln in links if ln.startswith(prefix)],
            "nft_tables": [t for t in tables if t.startswith(prefix) or t == NFT_TABLE]}


class Hosts:
    """Handle on the hosts of one :func:`hosts` block."""

    def __init__(self, names: list[str], prefix: str, subnet: str):
        self.names = list(names)
        self.prefix = prefix
        self.subnet = subnet
        self.bridge_ns = f"{prefix}br"
        self._procs: list[subprocess.Popen] = []

    # -- addressing --------------------------------------------------------

    def netns(self, host: str) -> str:
        """The namespace name of ``host``."""
        if host not in self.names:
            raise KeyError(f"unknown host {host!r} (hosts: {self.names})")
        return f"{self.prefix}{host}"

    def addr(self, host: str) -> str:
        """IPv4 address of ``host`` (``10.213.0.<index+1>``)."""
        self.netns(host)
        return f"{self.subnet}.{self.names.index(host) + 1}"

    def endpoint(self, host: str, port: int, proto: str = "tcp") -> str:
        """A Zenoh endpoint on ``host``, e.g. ``tcp/10.213.0.1:7447``."""
        return f"{proto}/{self.addr(host)}:{port}"

    # -- running -----------------------------------------------------------

    @property
    def processes(self) -> list[subprocess.Popen]:
        """Every process started with :meth:`popen`, in order."""
        return list(self._procs)

    def popen(self, host: str, argv: list[str], **kw) -> subprocess.Popen:
        """Start ``argv`` inside ``host`` (``ip netns exec``); the process is
        owned by PID, in its own session, and killed when the block exits."""
        kw.setdefault("start_new_session", True)
        p = subprocess.Popen(["ip", "netns", "exec", self.netns(host), *argv], **kw)
        self._procs.append(p)
        return p

    def run(self, host: str, argv: list[str], *, check: bool = True,
            timeout: float = 30) -> subprocess.CompletedProcess:
        """Run ``argv`` to completion inside ``host``."""
        return subprocess.run(["ip", "netns", "exec", self.netns(host), *argv],
                              capture_output=True, text=True, check=check, timeout=timeout)

    def wait_tcp(self, host: str, port: int, timeout: float = 15) -> None:
        """Wait until something listens on ``host``:``port`` (probed from inside)."""
        probe = (f"import socket; socket.create_connection(('{self.addr(host)}', {port}), "
                 "0.5).close()")
        deadline = time.monotonic() + timeout
        while True:
            if self.run(host, [sys.executable, "-c", probe], check=False).returncode == 0:
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"nothing listens on {self.addr(host)}:{port} in {host}")
            time.sleep(0.1)

    def stop_all(self) -> None:
        """Kill every process started with :meth:`popen` (process groups)."""
        for p in self._procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    p.kill()
        for p in self._procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                log.warning("process %d did not die", p.pid)

    # -- faults ------------------------------------------------------------

    def drop_packets(self, host: str, fraction: float, *, direction: str = "both") -> None:
        """Drop ``fraction`` (0..1) of ``host``'s packets on ``eth0``, at random
        (``numgen random mod 10000 < P drop``); 0 heals.  ``direction``:
        ``"out"``, ``"in"`` or ``"both"``."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction must be in [0, 1], got {fraction!r}")
        if direction not in ("in", "out", "both"):
            raise ValueError(f"direction must be 'in', 'out' or 'both', got {direction!r}")
        reason = nft_unavailable()
        if reason:
            raise RuntimeError(reason)
        self.heal(host)
        if fraction == 0.0:
            return
        p = int(round(fraction * 10000))
        lines = [f"table inet {NFT_TABLE} {{"]
        for hook, match in (("output", "oifname"), ("input", "iifname")):
            if direction in ("both", "out" if hook == "output" else "in"):
                lines += [f"  chain {hook} {{",
                          f"    type filter hook {hook} priority 0; policy accept;",
                          f'    {match} "eth0" numgen random mod 10000 < {p} counter drop',
                          "  }"]
        lines.append("}")
        subprocess.run(["ip", "netns", "exec", self.netns(host), "nft", "-f", "-"],
                       input="\n".join(lines) + "\n", text=True, check=True,
                       capture_output=True, timeout=30)
        log.info("%s: dropping %.2f%% of packets (%s)", host, 100 * fraction, direction)

    def heal(self, host: str | None = None) -> None:
        """Remove the packet-drop table from ``host`` (or from every host)."""
        if nft_unavailable():
            return
        for h in [host] if host else self.names:
            self.run(h, ["nft", "delete", "table", "inet", NFT_TABLE], check=False)

    def dropped(self, host: str) -> int:
        """Packets dropped so far on ``host`` by :meth:`drop_packets`."""
        r = self.run(host, ["nft", "list", "table", "inet", NFT_TABLE], check=False)
        return sum(int(n) for n in re.findall(r"counter packets (\d+)", r.stdout))


def _setup(net: Hosts) -> None:
    """Create the bridge namespace, the host namespaces, veths and addresses."""
    _ip("netns", "add", net.bridge_ns)
    _ip("-n", net.bridge_ns, "link", "add", "br0", "type", "bridge")
    _ip("-n", net.bridge_ns, "link", "set", "br0", "up")
    _ip("-n", net.bridge_ns, "link", "set", "lo", "up")
    for i, host in enumerate(net.names):
        ns = net.netns(host)
        port = f"p{i}"
        _ip("netns", "add", ns)
        # both ends created straight inside their namespaces: nothing in root
        _ip("link", "add", "eth0", "netns", ns, "type", "veth",
            "peer", "name", port, "netns", net.bridge_ns)
        _ip("-n", net.bridge_ns, "link", "set", port, "master", "br0")
        _ip("-n", net.bridge_ns, "link", "set", port, "up")
        _ip("-n", ns, "addr", "add", f"{net.addr(host)}/24", "dev", "eth0")
        _ip("-n", ns, "link", "set", "eth0", "up")
        _ip("-n", ns, "link", "set", "lo", "up")


def _teardown(net: Hosts) -> None:
    """Kill the processes, then delete every namespace of the block."""
    net.stop_all()
    for ns in [net.netns(h) for h in net.names] + [net.bridge_ns]:
        delete_namespace(ns)


@contextmanager
def hosts(names: list[str], *, subnet: str = SUBNET) -> Iterator[Hosts]:
    """Build one network namespace per name on a private bridge (see module doc).

    ``names``: 1..200 distinct host names, ``[a-z][a-z0-9]{0,7}``.  Yields a
    :class:`Hosts`; on exit (normal or not) kills every process started
    through it and deletes every namespace, link and nft table it made.
    """
    if not names or len(names) > 200:
        raise ValueError(f"need 1..200 hosts, got {len(names)}")
    for n in names:
        if not _NAME.match(n):
            raise ValueError(f"bad host name {n!r}: [a-z][a-z0-9]{{0,7}}")
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate host names in {names}")
    reason = netns_unavailable()
    if reason:
        raise RuntimeError(reason)
    cleanup_leftovers()
    net = Hosts(names, f"{BASE_PREFIX}{os.getpid()}-", subnet)
    for ns in [net.netns(h) for h in names] + [net.bridge_ns]:
        delete_namespace(ns)  # a previous block of this very process that failed
    try:
        _setup(net)
        yield net
    finally:
        _teardown(net)


__all__ = ["Hosts", "hosts", "netns_unavailable", "nft_unavailable", "leftovers",
           "cleanup_leftovers", "list_namespaces", "delete_namespace"]
