"""`hostbus`: a CAN (FD) bus between processes of one machine, over AF_UNIX datagram sockets.

python-can interface "hostbus" (entry point in pyproject.toml)::

    bus = can.Bus(interface="hostbus", channel="hil", fd=True, poll_us=0)

No network, no root, no namespace: every bus instance binds one AF_UNIX SOCK_DGRAM socket in its
channel's directory, and a send is one non-blocking datagram to each other socket there. A frame
reaches every other instance of the channel and never comes back to its sender (there is no
`receive_own_messages`: asking for it raises BusError).

Directory layout::

    $XDG_RUNTIME_DIR/hil-hostbus/          if XDG_RUNTIME_DIR is set, else /tmp/hil-hostbus-<uid>/
        <channel>/                          mode 0700, one per channel
            <pid>-<8 hex digits>.sock       mode 0600, one per bus instance (bound by process <pid>)

Both directories must belong to this user and grant nothing to group or other (BusError
otherwise). A sender caches the listing of its channel directory and lists it again only when
the directory's mtime changes (one fstat per send; listed again on every send for 20 ms after
a change, as mtime has the kernel tick's granularity). For each peer it keeps an unbound socket
connected to the peer's file: a send on it needs no path lookup and carries no sender address
(measured in one process: 1.8 µs per send + recvmsg, against 4.1 µs for sendto(path) from the
bound socket). A peer that refuses (ECONNREFUSED: its
socket was closed without removing its file, its process died) is dropped from the cache; its
file is removed only if process <pid> is gone (or a zombie). `shutdown()` removes the instance's
own file, and the channel directory once it is empty.

Wire layout: each datagram is one Linux `struct canfd_frame` (<linux/can.h>, host byte order)
cut after its `len` data bytes, 8 to 72 bytes; no other encoding::

    offset 0  u32 can_id   CAN ID | CAN_EFF_FLAG 0x80000000 | CAN_RTR_FLAG 0x40000000
                           | CAN_ERR_FLAG 0x20000000
    offset 4  u8  len      data bytes (0..8 classical; an FD length 0..8, 12, 16, 20, 24, 32,
                           48, 64, the data zero-padded up to it as SocketCAN does); the DLC
                           of a remote frame, which carries no data
    offset 5  u8  flags    CANFD_BRS 0x01, CANFD_ESI 0x02, CANFD_FDF 0x04 (set: an FD frame)
    offset 6  u8  __res0, __res1 (0)
    offset 8  data[len]

A classical bus (fd=False) ignores FD frames, as a SocketCAN raw socket without
CAN_RAW_FD_FRAMES does; sending an FD frame on it, more than 8 data bytes in a classical frame
or more than 64 in any raises BusError.

Receive time stamps: `msg.timestamp` is the kernel's SO_TIMESTAMPNS stamp (CLOCK_REALTIME
seconds), as for socketcan. For AF_UNIX datagrams Linux stamps the frame in the sender's
sendmsg() when the receiving socket has the option set (af_unix.c, unix_dgram_sendmsg), not in
recvmsg(): the stamp is the time the frame was queued, however late it is read. Measured across
two processes (Linux 6.18, a 2-core VM, 2026-12-16): stamp - the sender's time.time() just before
sendto = 6..29 µs (median 11 µs: Python's own call overhead), for frames read 66..157 ms later.

Receive: `recv(timeout)` with `poll_us` > 0 first polls without blocking (poll(0) and
recvmsg(MSG_DONTWAIT)) for min(poll_us, timeout), then blocks in select() for the rest. A
polling receiver occupies a core for its whole window: with frames due every 200 µs and
poll_us=300 it used 99.5 % of a core (5 % with poll_us=0); an idle recv(0.01) loop costs
poll_us / 10 ms (3.2 % at 300 µs). On a 2-core machine two polling roles leave no core for
anything else, and any other work that preempts one of them costs a whole time slice (ping-pong
p99 ~0.7 ms instead of ~40 µs when the machine was busy). `recv(0.0)` is one poll(0) when nothing
is queued (0.9..1.1 µs through `BusABC.recv` on that VM) and poll(0) + recvmsg + a Message for a
queued frame (6.0..7.5 µs; 9.6..10 µs behind one filtered-out frame). Filters are applied here,
before a Message is built (already_filtered=True), so `recv(0)` returns a matching frame even
with non-matching ones queued before it.

Send never blocks: a peer whose queue is full (EAGAIN) loses that frame, counted in
`bus.dropped[<peer file name>]`. An AF_UNIX datagram queue holds net.unix.max_dgram_qlen + 1
datagrams (10 + 1 by default; the sysctl is per network namespace, root can raise it), whatever
SO_RCVBUF says (the queue is charged to the sender): a receiver that falls more than 11 frames
behind loses frames. With a larger qlen the sender's SO_SNDBUF limits next, ~768 bytes per queued
frame: hostbus asks for 1 MiB per peer (the kernel doubles it: ~2700 frames; the default 212992
holds 278). `send(msg, timeout)` ignores `timeout`.
"""
from __future__ import annotations

import collections
import errno
import os
import secrets
import select
import socket
import stat
import struct
import threading
import time
from typing import Optional

import can
from can import BusABC, CanProtocol, Message

from hil.errors import BusError

INTERFACE = "hostbus"
DEFAULT_CHANNEL = "hil"

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x000007FF
CANFD_BRS = 0x01
CANFD_ESI = 0x02
CANFD_FDF = 0x04
CAN_MAX_DLEN = 8
CANFD_MAX_DLEN = 64
CANFD_MTU = 72

HEADER = struct.Struct("=IBB2x")
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
# the padded FD length of n data bytes, for n in 0..64
FD_PADDED = tuple(next(x for x in FD_LENGTHS if x >= n) for n in range(CANFD_MAX_DLEN + 1))

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # <asm-generic/socket.h>; also SCM_TIMESTAMPNS
TIMESPEC = struct.Struct("@qq")
ANCILLARY_SIZE = socket.CMSG_SPACE(TIMESPEC.size)

SUN_PATH_MAX = 107  # sizeof(sockaddr_un.sun_path) is 108, with the terminating NUL
PID_DIGITS = 7      # pid_max is at most 4194304
RACY_NS = 20_000_000  # a directory mtime this recent may hide a second change in the same tick
SOCKET_BUFFER = 1 << 20  # SO_SNDBUF per peer [bytes]; the kernel doubles it; a queued frame takes ~768
SUFFIX = ".sock"
PEER_GONE = (errno.ECONNREFUSED, errno.ENOTCONN, errno.ECONNRESET, errno.ENOENT)


def base_directory() -> str:
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime:
        return os.path.join(runtime, "hil-hostbus")
    return f"/tmp/hil-hostbus-{os.geteuid()}"


def check_channel(channel) -> str:
    """The channel name, or a BusError saying why it cannot name a directory of sockets."""

    if not isinstance(channel, str) or not channel:
        raise BusError(f"hostbus channel {channel!r}: a channel is a non-empty string (e.g. 'hil')")
    if "/" in channel or "\0" in channel or channel in (".", ".."):
        raise BusError(f"hostbus channel {channel!r}: a channel name is one directory name: no '/', "
                       "no NUL, not '.' or '..'")
    longest = os.path.join(base_directory(), channel, "9" * PID_DIGITS + "-" + "f" * 8 + SUFFIX)
    if len(os.fsencode(longest)) > SUN_PATH_MAX:
        raise BusError(f"hostbus channel {channel!r}: socket paths like {longest} would be "
                       f"{len(os.fsencode(longest))} bytes, more than an AF_UNIX address holds "
                       f"({SUN_PATH_MAX}); use a shorter channel name or a shorter XDG_RUNTIME_DIR")
    return channel


def _open_private_dir(where: str, target: str, parent_fd: Optional[int], channel: str) -> int:
    """An fd of directory `target` (relative to `parent_fd`, if not None), made 0700 if missing;
    BusError, naming it `where`, unless it is a real directory of this user that grants nothing
    to group or other."""

    try:
        os.mkdir(target, 0o700, dir_fd=parent_fd)
        os.chmod(target, 0o700, dir_fd=parent_fd)  # whatever the umask took away
    except FileExistsError:
        pass
    except OSError as exc:
        raise BusError(f"hostbus channel {channel!r}: cannot create {where}: {exc.strerror}") from None
    try:
        fd = os.open(target, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC, dir_fd=parent_fd)
    except OSError as exc:
        try:
            link = stat.S_ISLNK(os.lstat(target, dir_fd=parent_fd).st_mode)
        except OSError:
            link = False
        what = "is a symbolic link" if link else exc.strerror
        raise BusError(f"hostbus channel {channel!r}: {where}: {what}; it must be a directory of "
                       "this user with mode 0700") from None
    st = os.fstat(fd)
    problem = None
    if st.st_uid != os.geteuid():
        problem = f"is owned by uid {st.st_uid}, not by this user (uid {os.geteuid()})"
    elif st.st_mode & 0o077:
        problem = f"has group/other access (mode {stat.S_IMODE(st.st_mode):04o}; it must be 0700)"
    if problem:
        os.close(fd)
        raise BusError(f"hostbus channel {channel!r}: directory {where} {problem}; remove it, or set "
                       "XDG_RUNTIME_DIR to a private directory")
    return fd


def _owner_gone(name: str) -> bool:
    """Whether the process named in socket file `name` (<pid>-...) no longer runs."""

    try:
        pid = int(name.split("-", 1)[0])
    except ValueError:
        return False
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
    except FileNotFoundError:
        return True
    except (OSError, IndexError):
        return False
    return state in (b"Z", b"X")


def _is_live(path: str) -> bool:
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        probe.connect(path)
        return True
    except OSError:
        return False
    finally:
        probe.close()


class HostBus(BusABC):
    """A CAN bus shared by the processes of this machine that open the same channel.

    :param channel: the channel name (one directory name), default "hil".
    :param fd: send and receive CAN FD frames (classical frames too); else classical frames only.
    :param poll_us: a receive with a timeout polls without blocking for this long first [µs].
    :param can_filters: see :meth:`can.BusABC.set_filters`; applied before a Message is built.

    `dropped`: frames lost per peer socket file because its queue was full. `malformed`:
    datagrams received that were not a frame of the layout above (skipped).
    """

    def __init__(self, channel: str = DEFAULT_CHANNEL, fd: bool = False, poll_us: float = 0,
                 can_filters=None, receive_own_messages: bool = False, **kwargs) -> None:
        check_channel(channel)
        if receive_own_messages:
            raise BusError(f"hostbus channel {channel!r}: receive_own_messages is not supported "
                           "(a hostbus never echoes a frame to its sender)")
        try:
            poll_us = float(poll_us)
        except (TypeError, ValueError):
            poll_us = -1.0
        if not poll_us >= 0:
            raise BusError(f"hostbus channel {channel!r}: poll_us must be a number >= 0 [µs]")
        self.channel = channel
        self._fd = bool(fd)
        self._poll_s = poll_us * 1e-6
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self.dropped: collections.Counter[str] = collections.Counter()
        self.malformed = 0
        self._filters_c: Optional[tuple] = None
        self._peers: tuple = ()  # ((file name, connected socket), ...)
        self._peer_fds: tuple = (None, ())  # (_peers, their ((file name, fd), ...))
        self._refused: set[str] = set()
        self._scanned_mtime = -1
        self._racy = True
        self._scan_lock = threading.Lock()
        self._sock = self._dir_fd = None
        self._closed = False

        self._base = base_directory()
        self.directory = os.path.join(self._base, channel)
        self._name = f"{os.getpid()}-{secrets.token_hex(4)}{SUFFIX}"
        self.path = os.path.join(self.directory, self._name)
        try:
            self._bind()
        except BaseException:
            self._close()
            raise
        self.channel_info = f"hostbus channel '{channel}' ({self.path})"
        self._poller = select.poll()
        self._poller.register(self._sock, select.POLLIN)
        try:
            super().__init__(channel=channel, can_filters=can_filters, fd=fd, poll_us=poll_us, **kwargs)
        except BaseException:
            self._close()
            raise

    def _bind(self) -> None:
        sock = self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        sock.setblocking(False)
        for _ in range(5):
            # a last member leaving may remove the channel directory between our mkdir and bind
            base_fd = _open_private_dir(self._base, self._base, None, self.channel)
            try:
                dir_fd = _open_private_dir(self.directory, self.channel, base_fd, self.channel)
            finally:
                os.close(base_fd)
            try:
                sock.bind(self.path)
            except FileNotFoundError:
                os.close(dir_fd)
                continue
            except OSError as exc:
                os.close(dir_fd)
                raise BusError(f"hostbus channel {self.channel!r}: cannot bind {self.path}: "
                               f"{exc.strerror}") from None
            self._dir_fd = dir_fd
            os.chmod(self._name, 0o600, dir_fd=dir_fd)
            return
        raise BusError(f"hostbus channel {self.channel!r}: {self.directory} kept disappearing while "
                       "binding a socket in it")

    # -- membership ---------------------------------------------------------------------------
    def _current_peers(self) -> tuple:
        if os.stat(self._dir_fd).st_mtime_ns != self._scanned_mtime or self._racy:
            self._rescan()
        return self._peers

    def _rescan(self) -> None:
        with self._scan_lock:
            if self._closed:
                return
            mtime = os.stat(self._dir_fd).st_mtime_ns
            names = {n for n in os.listdir(self._dir_fd) if n.endswith(SUFFIX) and n != self._name}
            self._refused &= names
            old = dict(self._peers)
            peers = []
            for name in sorted(names - self._refused):
                sock = old.pop(name, None)
                if sock is None:
                    sock = self._connect(name)
                if sock is not None:
                    peers.append((name, sock))
            for sock in old.values():
                sock.close()
            self._peers = tuple(peers)
            self._scanned_mtime = mtime
            self._racy = time.time_ns() - mtime < RACY_NS

    def _connect(self, name: str) -> Optional[socket.socket]:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
        sock.setblocking(False)
        try:
            sock.connect(os.path.join(self.directory, name))
        except ConnectionRefusedError:
            sock.close()
            self._refuse(name)
            return None
        except OSError:  # gone meanwhile
            sock.close()
            return None
        return sock

    def _refuse(self, name: str) -> None:
        self._refused.add(name)
        if _owner_gone(name):
            try:
                os.unlink(name, dir_fd=self._dir_fd)
            except OSError:
                pass

    def _drop(self, name: str) -> None:
        with self._scan_lock:
            for peer, sock in self._peers:
                if peer == name:
                    sock.close()
            self._peers = tuple(p for p in self._peers if p[0] != name)
            if not self._closed:
                self._refuse(name)

    # -- frames -------------------------------------------------------------------------------
    def _encode(self, msg: Message) -> bytes:
        data = msg.data or b""
        n = len(data)
        if msg.is_extended_id:
            if not 0 <= msg.arbitration_id <= CAN_EFF_MASK:
                raise BusError(f"{self.channel_info}: extended CAN ID 0x{msg.arbitration_id:X} is out of range")
            can_id = msg.arbitration_id | CAN_EFF_FLAG
        else:
            if not 0 <= msg.arbitration_id <= CAN_SFF_MASK:
                raise BusError(f"{self.channel_info}: 11-bit CAN ID 0x{msg.arbitration_id:X} is out of range "
                               "(is_extended_id=False)")
            can_id = msg.arbitration_id
        if msg.is_error_frame:
            can_id |= CAN_ERR_FLAG
        if msg.is_fd:
            if not self._fd:
                raise BusError(f"{self.channel_info}: CAN FD frame 0x{msg.arbitration_id:X} on a classical "
                               "bus (open it with fd=True)")
            if n > CANFD_MAX_DLEN:
                raise BusError(f"{self.channel_info}: frame 0x{msg.arbitration_id:X} has {n} data bytes, "
                               f"a CAN FD frame carries at most {CANFD_MAX_DLEN}")
            if msg.is_remote_frame:
                raise BusError(f"{self.channel_info}: frame 0x{msg.arbitration_id:X}: CAN FD has no remote frames")
            flags = CANFD_FDF | (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator else 0)
            length = FD_PADDED[n]
            return HEADER.pack(can_id, length, flags) + bytes(data) + bytes(length - n)
        if n > CAN_MAX_DLEN:
            raise BusError(f"{self.channel_info}: frame 0x{msg.arbitration_id:X} has {n} data bytes, a "
                           f"classical CAN frame carries at most {CAN_MAX_DLEN}"
                           + (" (set is_fd=True for CAN FD)" if self._fd and n <= CANFD_MAX_DLEN else ""))
        if msg.is_remote_frame:
            return HEADER.pack(can_id | CAN_RTR_FLAG, min(msg.dlc, CAN_MAX_DLEN), 0)
        return HEADER.pack(can_id, n, 0) + bytes(data)

    def send(self, msg: Message, timeout: Optional[float] = None) -> None:
        """Send `msg` to every other instance of the channel; never blocks (`timeout` is ignored)."""

        if self._closed:
            raise BusError(f"{self.channel_info}: send on a bus that was shut down")
        frame = self._encode(msg)
        for name, sock in self._current_peers():
            try:
                sock.send(frame)
            except OSError as exc:
                self.send_failed(name, exc.errno)

    def peer_sockets(self) -> tuple:
        """((file name, file descriptor), ...): the sockets a send goes to now, one per other
        member of the channel, for a sender outside Python (plant_fmu.sync_answer), which reports
        each failed datagram to `send_failed`."""
        if self._closed:
            raise BusError(f"{self.channel_info}: send on a bus that was shut down")
        peers = self._current_peers()
        if peers is not self._peer_fds[0]:  # the same tuple while the membership is unchanged
            self._peer_fds = peers, tuple((name, sock.fileno()) for name, sock in peers)
        return self._peer_fds[1]

    def send_failed(self, name: str, err: int) -> None:
        """A datagram to peer `name` failed with errno `err`: a full queue loses the frame
        (counted in `dropped`), a peer gone is forgotten, anything else is a BusError."""
        if err in (errno.EAGAIN, errno.EWOULDBLOCK):
            self.dropped[name] += 1
        elif err in PEER_GONE:
            self._drop(name)
        else:
            raise BusError(f"{self.channel_info}: cannot send to {name}: {os.strerror(err)}")

    def _read(self) -> Optional[Message]:
        """The first queued frame that passes the filters (others are discarded), or None when the
        queue is empty."""

        sock, poll = self._sock, self._poller.poll
        while poll(0):
            try:
                data, anc, flags, _ = sock.recvmsg(CANFD_MTU, ANCILLARY_SIZE, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return None
            if len(data) < HEADER.size or flags & socket.MSG_TRUNC:
                self.malformed += 1
                continue
            can_id, length, fl = HEADER.unpack_from(data)
            remote = can_id & CAN_RTR_FLAG
            is_fd = fl & CANFD_FDF
            if len(data) != HEADER.size + (0 if remote else length) or length > (CANFD_MAX_DLEN if is_fd else CAN_MAX_DLEN):
                self.malformed += 1
                continue
            if is_fd and not self._fd:
                continue
            extended = can_id & CAN_EFF_FLAG
            arb = can_id & (CAN_EFF_MASK if extended else CAN_SFF_MASK)
            filters = self._filters_c
            if filters is not None:
                for f_id, f_mask, f_ext in filters:
                    if (f_ext is None or f_ext == bool(extended)) and (f_id ^ arb) & f_mask == 0:
                        break
                else:
                    continue
            if anc:
                sec, nsec = TIMESPEC.unpack_from(anc[0][2])
                stamp = sec + nsec * 1e-9
            else:
                stamp = time.time()
            return Message(timestamp=stamp, arbitration_id=arb, is_extended_id=bool(extended),
                           is_remote_frame=bool(remote), is_error_frame=bool(can_id & CAN_ERR_FLAG),
                           is_fd=bool(is_fd), bitrate_switch=bool(fl & CANFD_BRS),
                           error_state_indicator=bool(fl & CANFD_ESI), dlc=length,
                           data=data[HEADER.size:], channel=self.channel, check=False)
        return None

    def _recv_internal(self, timeout: Optional[float]) -> tuple[Optional[Message], bool]:
        try:
            msg = self._read()
            if msg is not None or (timeout is not None and timeout <= 0):
                return msg, True
            now = time.perf_counter()
            end = None if timeout is None else now + timeout
            if self._poll_s > 0:
                spin_end = now + (self._poll_s if timeout is None else min(self._poll_s, timeout))
                while time.perf_counter() < spin_end:
                    msg = self._read()
                    if msg is not None:
                        return msg, True
            while True:
                if end is None:
                    left = None
                else:
                    left = end - time.perf_counter()
                    if left <= 0:
                        return None, True
                if self._wait(left):
                    msg = self._read()
                    if msg is not None:
                        return msg, True
        except (OSError, ValueError) as exc:
            if self._closed:
                raise BusError(f"{self.channel_info}: receive on a bus that was shut down") from None
            raise BusError(f"{self.channel_info}: receive failed: {exc}") from None

    def _wait(self, left: Optional[float]) -> bool:
        """Block until a datagram is queued or `left` seconds have passed (None: forever)."""
        fd = self._sock.fileno()
        if fd < 1024:  # FD_SETSIZE; select has µs resolution, poll only ms
            return bool(select.select((fd,), (), (), left)[0])
        return bool(self._poller.poll(None if left is None else max(1, int(left * 1e3 + 0.999))))

    def _apply_filters(self, filters) -> None:
        if not filters:
            self._filters_c = None
            return
        out = []
        for f in filters:
            try:
                out.append((int(f["can_id"]), int(f["can_mask"]), bool(f["extended"]) if "extended" in f else None))
            except (KeyError, TypeError, ValueError):
                raise BusError(f"hostbus channel {self.channel!r}: bad filter {f!r}: need can_id, can_mask "
                               "and optionally extended") from None
        self._filters_c = tuple(out)

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        """Stop periodic tasks, close the sockets, remove this instance's socket file, and the
        channel directory if no other instance is left in it."""
        super().shutdown()
        self._close()

    def _close(self) -> None:
        with self._scan_lock:
            if self._closed:
                return
            self._closed = True
            for _, sock in self._peers:
                sock.close()
            self._peers = ()
        if self._sock is not None:
            self._sock.close()
        if self._dir_fd is not None:
            try:
                os.unlink(self._name, dir_fd=self._dir_fd)
            except FileNotFoundError:
                pass
            os.close(self._dir_fd)
            try:
                os.rmdir(self.directory)
            except OSError:
                pass  # not empty: others are still on the channel

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        """The channels with at least one live instance."""
        base = base_directory()
        try:
            channels = sorted(e.name for e in os.scandir(base) if e.is_dir(follow_symlinks=False))
        except OSError:
            return []
        found = []
        for channel in channels:
            d = os.path.join(base, channel)
            try:
                names = [n for n in os.listdir(d) if n.endswith(SUFFIX)]
            except OSError:
                continue
            if any(_is_live(os.path.join(d, n)) for n in names):
                found.append({"interface": INTERFACE, "channel": channel})
        return found

