"""Two hosts on this machine: network namespaces joined through a relay namespace.

::

    commander ns  --veth--  relay ns  --veth--  executor ns
    10.X.Y.2/30        10.X.Y.1 | 10.X.Y.5        10.X.Y.6/30

The relay namespace routes nothing: the only way from the commander to the
executor is the user-space relay (:mod:`telegrasp.lab.wan.relay`) listening
on ``10.X.Y.1`` and forwarding to ``10.X.Y.6``.  The addresses exist only
inside these namespaces (a random ``10.X.Y.0/29`` per set, so that several
can coexist); nothing is sent anywhere else.  :func:`two_hosts` tears every
namespace (and with it every veth) down when it ends, also on failure.
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass


class NamespacesUnavailable(RuntimeError):
    """This machine cannot create network namespaces (not root, no ``ip``)."""


@dataclass(frozen=True)
class Hosts:
    """The namespaces and their addresses."""

    commander_ns: str
    relay_ns: str
    executor_ns: str
    commander_ip: str
    #: Where the commander reaches "the executor": the relay's near side.
    relay_commander_side_ip: str
    relay_executor_side_ip: str
    executor_ip: str

    def run_in(self, ns: str, args: list[str]) -> list[str]:
        """``args`` as a command that runs inside ``ns``."""
        return ["ip", "netns", "exec", ns, *args]


def _ip(*args: str) -> None:
    res = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise NamespacesUnavailable(f"ip {' '.join(args)}: {res.stderr.strip()}")


def available() -> str | None:
    """None when namespaces can be made here, else why not."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    name = f"tgprobe{secrets.token_hex(3)}"
    try:
        _ip("netns", "add", name)
    except NamespacesUnavailable as exc:
        return str(exc)
    _ip("netns", "del", name)
    return None


@contextmanager
def two_hosts() -> Iterator[Hosts]:
    """Create the three namespaces and two veth pairs; delete them all at the end.

    Raises
    ------
    NamespacesUnavailable
        When a namespace or link cannot be made (the ones made are removed).
    """
    tag = secrets.token_hex(3)
    x, z, y = 100 + secrets.randbelow(100), secrets.randbelow(256), secrets.randbelow(32) * 8

    def addr(k: int) -> str:
        return f"10.{x}.{z}.{y + k}"

    hosts = Hosts(f"tgc-{tag}", f"tgr-{tag}", f"tge-{tag}", addr(2), addr(1), addr(5), addr(6))
    made: list[str] = []
    try:
        for ns in (hosts.commander_ns, hosts.relay_ns, hosts.executor_ns):
            _ip("netns", "add", ns)
            made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        for (a_ns, a_ip), (b_ns, b_ip), name in (
                ((hosts.commander_ns, hosts.commander_ip),
                 (hosts.relay_ns, hosts.relay_commander_side_ip), "c"),
                ((hosts.executor_ns, hosts.executor_ip),
                 (hosts.relay_ns, hosts.relay_executor_side_ip), "e")):
            a, b = f"tg{name}a{tag}", f"tg{name}b{tag}"
            # created inside the first namespace, so no link ever exists in this one
            _ip("-n", a_ns, "link", "add", a, "type", "veth", "peer", "name", b,
                "netns", b_ns)
            _ip("-n", a_ns, "addr", "add", f"{a_ip}/30", "dev", a)
            _ip("-n", b_ns, "addr", "add", f"{b_ip}/30", "dev", b)
            _ip("-n", a_ns, "link", "set", a, "up")
            _ip("-n", b_ns, "link", "set", b, "up")
        yield hosts
    finally:
        for ns in reversed(made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)


__all__ = ["Hosts", "two_hosts", "available", "NamespacesUnavailable"]
