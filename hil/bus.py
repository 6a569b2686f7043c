"""The bus is whatever python-can opens: a configuration, never a hard-coded interface.

A bus spec on the command line is `INTERFACE[:CHANNEL]`, e.g. `socketcan:vcan0`, `socketcan:can0`,
`udp_multicast` (only inside a private namespace, see `hil.netns`), or `virtual:NAME` (in one
process only, for unit tests).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import time
from dataclasses import asdict, dataclass
from pathlib import Path

UDP_GROUP = "239.74.163.2"  # python-can's default IPv4 group, kept inside the namespace
ARPHRD_CAN = 280
SUPPORTED = ("socketcan", "udp_multicast", "virtual")


class BusError(RuntimeError):
    pass


@dataclass(frozen=True)
class BusConfig:
    interface: str = "virtual"
    channel: str = "hil"
    fd: bool = True
    # The physical bus the user deploys on; vcan has no bit timing, so the schedule is checked
    # against these figures.
    bitrate: int = 1_000_000
    data_bitrate: int = 8_000_000
    netns: str | None = None  # set by `hil run` when it made a private namespace

    @classmethod
    def parse(cls, spec: str, **kw) -> "BusConfig":
        interface, _, channel = spec.partition(":")
        if interface not in SUPPORTED:
            raise BusError(f"bus {spec!r}: interface {interface!r} is not one of {', '.join(SUPPORTED)}")
        if not channel:
            channel = {"socketcan": "vcan0", "udp_multicast": UDP_GROUP, "virtual": "hil"}[interface]
        return cls(interface=interface, channel=channel, **kw)

    @property
    def spec(self) -> str:
        return f"{self.interface}:{self.channel}"

    def to_dict(self) -> dict:
        return asdict(self)


def open_bus(cfg: BusConfig, can_filters: list[dict] | None = None, **kw):
    """A python-can bus for `cfg`. A refused `udp_multicast` outside a namespace is the safety rule."""
    import can

    if cfg.interface == "udp_multicast" and not in_private_namespace():
        raise BusError("udp_multicast outside a private network namespace would send frames off this "
                       "machine; `hil run` creates a namespace for it (run as root)")
    args = dict(interface=cfg.interface, channel=cfg.channel, can_filters=can_filters, **kw)
    if cfg.interface in ("socketcan", "udp_multicast"):
        args["fd"] = cfg.fd
    if cfg.interface == "udp_multicast":
        args["hop_limit"] = 0  # TTL 0: a datagram never leaves the host, even if routed
    if cfg.interface == "virtual" and cfg.fd:
        args["protocol"] = can.CanProtocol.CAN_FD
    try:
        return can.Bus(**args)
    except (OSError, can.CanError) as exc:
        raise BusError(f"cannot open bus {cfg.spec}: {exc}") from None


def in_private_namespace() -> bool:
    """True when this process's network namespace has no interface but loopback, so nothing it
    sends can leave the machine (what `hil.netns` makes; the host's namespace has eth0 and co)."""
    import socket

    try:
        return {name for _, name in socket.if_nameindex()} == {"lo"}
    except OSError:
        return False


def can_interfaces() -> list[str]:
    """Names of SocketCAN interfaces that exist here (vcan*, can*), virtual ones first."""
    out = []
    for dev in sorted(Path("/sys/class/net").glob("*")):
        try:
            if int((dev / "type").read_text()) == ARPHRD_CAN:
                out.append(dev.name)
        except (OSError, ValueError):
            continue
    return sorted(out, key=lambda n: (not n.startswith("vcan"), n))


VCAN_SETUP = ("sudo modprobe vcan", "sudo ip link add dev vcan0 type vcan",
              "sudo ip link set vcan0 mtu 72 up")


def try_create_vcan(name: str = "vcan0") -> bool:
    if os.geteuid() != 0 or not shutil.which("ip"):
        return False
    subprocess.run(["modprobe", "vcan"], capture_output=True, timeout=10)
    r = subprocess.run(["ip", "link", "add", "dev", name, "type", "vcan"], capture_output=True, timeout=10)
    if r.returncode:
        return False
    subprocess.run(["ip", "link", "set", name, "mtu", "72", "up"], capture_output=True, timeout=10)
    return True


def choose_bus(**kw) -> BusConfig:
    """What `hil run` uses when the user names no bus.

    An existing vcan or can interface; else a vcan0 it creates; else, as root, udp_multicast in a
    private namespace; else a clear error with the commands that set up vcan0.
    """
    from . import netns

    found = can_interfaces()
    if found:
        return BusConfig(interface="socketcan", channel=found[0], **kw)
    if try_create_vcan():
        return BusConfig(interface="socketcan", channel="vcan0", **kw)
    if netns.can_create():
        return BusConfig(interface="udp_multicast", channel=UDP_GROUP, **kw)
    raise BusError("no CAN bus here: no vcan/can interface, none could be created, and a private "
                   "namespace for udp_multicast needs root. Set up vcan0 with:\n  "
                   + "\n  ".join(VCAN_SETUP))


def recv_spin(bus, timeout: float, spin_s: float):
    """bus.recv, but poll without sleeping for the first `spin_s` seconds.

    Waking a blocked receiver costs 35-50 µs on this VM (shared/notes/environment.md); in the
    cyclic path the next frame is usually microseconds away, so polling first trades CPU for
    latency. Returns None after `timeout` seconds."""
    end_spin = time.perf_counter() + min(spin_s, timeout)
    while True:
        msg = bus.recv(0.0)
        if msg is not None:
            return msg
        if time.perf_counter() >= end_spin:
            break
    left = timeout - spin_s
    return bus.recv(left) if left > 0 else None
