"""The C side of a python-can bus (canio.h), for a loop in C: hostbus, SocketCAN and
udp_multicast have one; the others (virtual, a bus that injects faults or splits the axes) do
not, and their roles run the cycle in Python."""
from __future__ import annotations

import ctypes
from pathlib import Path
from typing import NamedTuple

import can

from hil import native
from hil.can.hostbus import HostBus

SOURCES = [Path(__file__).with_name("socketcan.c")]
UDP_SOURCES = [Path(__file__).with_name("udp_multicast.c")]


class CanIo(NamedTuple):
    """canio.h's struct: the transport's context and its send and receive functions."""

    ctx: int
    send: int
    recv: int
    recv_batch: int
    owner: object  # what keeps ctx alive


class _SocketcanIo:
    def __init__(self, bus):
        lib = native.load("socketcan", SOURCES)
        lib.sc_open.restype = ctypes.c_void_p
        lib.sc_open.argtypes = (ctypes.c_int, ctypes.c_int)
        lib.sc_free.argtypes = (ctypes.c_void_p,)
        self._lib = lib
        self.ctx = lib.sc_open(bus.socket.fileno(), int(bus.protocol == can.CanProtocol.CAN_FD))
        self.bus = bus

    def __del__(self):
        if getattr(self, "ctx", None):
            self._lib.sc_free(self.ctx)
            self.ctx = None


class _UdpMulticastIo:
    """udp_multicast.c on the socket python-can's UdpMulticastBus opened and joined."""

    def __init__(self, bus):
        lib = native.load("udp_multicast", UDP_SOURCES)
        lib.uc_open.restype = ctypes.c_void_p
        lib.uc_open.argtypes = (ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_int)
        lib.uc_free.argtypes = (ctypes.c_void_p,)
        self._lib = lib
        mc = bus._multicast  # python-can's GeneralPurposeUdpMulticastBus: its socket, group and port
        self.ctx = lib.uc_open(mc._socket.fileno(), mc.group.encode(), int(mc.port),
                               int(bus.protocol == can.CanProtocol.CAN_FD))
        if not self.ctx:
            raise OSError(f"udp_multicast: group {mc.group!r} is no IPv4 or IPv6 address")
        self.bus = bus

    def __del__(self):
        if getattr(self, "ctx", None):
            self._lib.uc_free(self.ctx)
            self.ctx = None


def _udp_multicast(bus) -> bool:
    # python-can's own class with the attributes this version has; another version runs the
    # cycle in Python rather than guess at its internals
    return (type(bus).__name__ == "UdpMulticastBus" and type(bus).__module__ == "can.interfaces.udp_multicast.bus"
            and hasattr(getattr(bus, "_multicast", None), "_socket"))


def canio_for(bus) -> CanIo | None:
    """The bus's C side, or None where it has none."""
    if type(bus) is HostBus:
        return CanIo(*bus.canio(), bus)
    if type(bus).__name__ == "SocketcanBus" and type(bus).__module__ == "can.interfaces.socketcan.socketcan":
        io = _SocketcanIo(bus)
        send, recv, recv_batch = (native.address(io._lib, f) for f in ("sc_send", "sc_recv", "sc_recv_batch"))
        return CanIo(io.ctx, send, recv, recv_batch, io)
    if _udp_multicast(bus):
        udp = _UdpMulticastIo(bus)
        send, recv, recv_batch = (native.address(udp._lib, f) for f in ("uc_send", "uc_recv", "uc_recv_batch"))
        return CanIo(udp.ctx, send, recv, recv_batch, udp)
    return None
