"""The C side of udp_multicast (hil/can/udp_multicast.c): the frames it sends are python-can's
packed frames, it reads python-can's, and it drops the echo of its own datagrams.

The sockets here are unicast on 127.0.0.1 (a datagram to a socket's own address comes back to
it as a multicast group member's own does), so no namespace is needed."""
from __future__ import annotations

import contextlib
import ctypes
import socket

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from hil import native
from hil.can.canio import UDP_SOURCES

EFF, RTR = 0x80000000, 0x40000000
FDF, BRS = 0x04, 0x01


class Frame(ctypes.Structure):  # canio.h's canio_frame
    _fields_ = [("can_id", ctypes.c_uint32), ("len", ctypes.c_uint8), ("flags", ctypes.c_uint8),
                ("lost", ctypes.c_uint16), ("stamp_ns", ctypes.c_int64), ("data", ctypes.c_uint8 * 64)]


@pytest.fixture()
def lib():
    lib = native.load("udp_multicast", UDP_SOURCES)
    lib.uc_open.restype = ctypes.c_void_p
    lib.uc_open.argtypes = (ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_int)
    lib.uc_free.argtypes = (ctypes.c_void_p,)
    for f in (lib.uc_send, lib.uc_recv):
        f.argtypes = (ctypes.c_void_p, ctypes.POINTER(Frame), ctypes.c_int64)
    lib.uc_counts.argtypes = (ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint64 * 3))
    return lib


@pytest.fixture()
def pair():
    """(ours, theirs): two UDP sockets on 127.0.0.1; `ours` sends to itself, as a member of a
    multicast group hears its own datagrams."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
            s.settimeout(2.0)
        yield socks
    finally:
        for s in socks:
            s.close()


@contextlib.contextmanager
def io_on(lib, sock, fd_frames=True):
    ctx = lib.uc_open(sock.fileno(), b"127.0.0.1", sock.getsockname()[1], int(fd_frames))
    assert ctx
    try:
        yield ctx
    finally:
        lib.uc_free(ctx)


def frame(can_id, data=b"", flags=0, length=None):
    f = Frame(can_id=can_id, len=len(data) if length is None else length, flags=flags)
    f.data[:len(data)] = list(data)
    return f


def counts(lib, ctx):
    out = (ctypes.c_uint64 * 3)()
    lib.uc_counts(ctx, ctypes.byref(out))
    return dict(zip(("send_lost", "malformed", "echoes"), out))


MESSAGES = [
    can.Message(arbitration_id=0x080, data=b"\x07", is_extended_id=False),
    can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True),
    can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False),
    can.Message(arbitration_id=0x201, data=bytes(range(64)), is_fd=True, bitrate_switch=True, is_extended_id=False),
    can.Message(arbitration_id=0x000, data=b"", is_extended_id=False),
]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: f"{m.arbitration_id:#x}")
def test_python_can_reads_what_the_c_side_sends_and_the_c_side_reads_what_python_can_sends(lib, pair, msg):
    ours, theirs = pair
    flags = (FDF | (BRS if msg.bitrate_switch else 0)) if msg.is_fd else 0
    can_id = msg.arbitration_id | (EFF if msg.is_extended_id else 0) | (RTR if msg.is_remote_frame else 0)
    with io_on(lib, ours) as ctx:
        # C -> python-can: the datagram goes to ours (its own address); theirs reads it by name
        ctx_to_theirs = lib.uc_open(ours.fileno(), b"127.0.0.1", theirs.getsockname()[1], 1)
        try:
            f = frame(can_id, bytes(msg.data), flags, msg.dlc)
            assert lib.uc_send(ctx_to_theirs, ctypes.byref(f), 0) == 0
        finally:
            lib.uc_free(ctx_to_theirs)
        got = unpack_message(theirs.recv(4096), check=True)
        assert (got.arbitration_id, got.is_extended_id, got.is_remote_frame, got.dlc, bytes(got.data), got.is_fd,
                got.bitrate_switch) == (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc,
                                        bytes(msg.data), msg.is_fd, msg.bitrate_switch)
        # python-can -> C
        theirs.sendto(pack_message(msg), ours.getsockname())
        into = Frame()
        assert lib.uc_recv(ctx, ctypes.byref(into), 1_000_000_000) == 1
        assert (into.can_id, into.len, into.flags & (FDF | BRS)) == (can_id, msg.dlc, flags)
        assert bytes(into.data[:len(msg.data)]) == bytes(msg.data) and into.stamp_ns > 0


def test_its_own_datagrams_are_not_read_back_and_a_neighbour_s_identical_frame_is(lib, pair):
    ours, theirs = pair
    with io_on(lib, ours) as ctx:
        sync = frame(0x080, b"\x01")
        for _ in range(3):
            assert lib.uc_send(ctx, ctypes.byref(sync), 0) == 0  # to itself: an echo each
        theirs.sendto(pack_message(can.Message(arbitration_id=0x080, data=b"\x01", is_extended_id=False)),
                      ours.getsockname())
        into = Frame()
        assert lib.uc_recv(ctx, ctypes.byref(into), 1_000_000_000) == 1  # the neighbour's, past 3 echoes
        assert (into.can_id, into.len, into.data[0]) == (0x080, 1, 1)
        assert lib.uc_recv(ctx, ctypes.byref(into), 0) == 0
        assert counts(lib, ctx) == {"send_lost": 0, "malformed": 0, "echoes": 3}


def test_a_datagram_that_is_no_frame_is_counted_and_skipped_and_fd_frames_skip_a_classical_bus(lib, pair):
    ours, theirs = pair
    with io_on(lib, ours, fd_frames=False) as ctx:
        for junk in (b"", b"\xff\x00", b"\x81\xa3dlc\x05", pack_message(can.Message(arbitration_id=0x800))[:-3]):
            theirs.sendto(junk, ours.getsockname())
        theirs.sendto(pack_message(can.Message(arbitration_id=0x201, data=bytes(12), is_fd=True)), ours.getsockname())
        theirs.sendto(pack_message(can.Message(arbitration_id=0x181, data=b"\x05", is_extended_id=False)), ours.getsockname())
        into = Frame()
        assert lib.uc_recv(ctx, ctypes.byref(into), 1_000_000_000) == 1
        assert (into.can_id, into.len, into.data[0]) == (0x181, 1, 5)
        assert counts(lib, ctx)["malformed"] == 4
        fd = frame(0x201, bytes(12), FDF)
        assert lib.uc_send(ctx, ctypes.byref(fd), 0) < 0  # no FD frame on a classical bus
