"""CiA 301 SDO server, expedited transfers (every object of a CiA 402 drive's setup fits in 4 bytes).

Pure: a request's 8 bytes in, the response's 8 bytes out. Reads and writes go through two
callbacks, so the drive decides what an object means.
"""
from __future__ import annotations

import struct
from typing import Callable

# Abort codes, CiA 301 table 22
ABORT_COMMAND = 0x05040001         # client/server command specifier not valid or unknown
ABORT_WRITE_ONLY = 0x06010001      # attempt to read a write only object
ABORT_READ_ONLY = 0x06010002       # attempt to write a read only object
ABORT_NO_OBJECT = 0x06020000       # object does not exist in the object dictionary
ABORT_NOT_MAPPABLE = 0x06040041    # object cannot be mapped to the PDO
ABORT_LENGTH = 0x06070010          # data type does not match, length of service parameter does not match
ABORT_NO_SUBINDEX = 0x06090011     # sub-index does not exist
ABORT_VALUE_RANGE = 0x06090030     # invalid value for parameter
ABORT_GENERAL = 0x08000000
ABORT_DEVICE_STATE = 0x08000022    # data cannot be transferred because of the present device state

ABORT_TEXT = {
    ABORT_COMMAND: "command specifier not valid", ABORT_WRITE_ONLY: "write-only object",
    ABORT_READ_ONLY: "read-only object", ABORT_NO_OBJECT: "object does not exist",
    ABORT_NOT_MAPPABLE: "object cannot be mapped to the PDO", ABORT_LENGTH: "length does not match",
    ABORT_NO_SUBINDEX: "sub-index does not exist", ABORT_VALUE_RANGE: "invalid value",
    ABORT_GENERAL: "general error", ABORT_DEVICE_STATE: "not allowed in the present device state",
}

_HEAD = struct.Struct("<BHB")


class SdoAbort(Exception):
    def __init__(self, code: int, detail: str = ""):
        super().__init__(f"SDO abort 0x{code:08X} ({ABORT_TEXT.get(code, 'unknown')}){': ' + detail if detail else ''}")
        self.code = code


def abort_frame(index: int, sub: int, code: int) -> bytes:
    return _HEAD.pack(0x80, index, sub) + struct.pack("<I", code)


class SdoServer:
    """`read(index, sub) -> bytes` and `write(index, sub, data: bytes)` raise SdoAbort to refuse."""

    def __init__(self, read: Callable[[int, int], bytes], write: Callable[[int, int, bytes], None]):
        self.read = read
        self.write = write
        self.aborts: list[tuple[int, int, int]] = []  # (index, sub, code), newest last

    def handle(self, data: bytes) -> bytes | None:
        if len(data) != 8:
            return abort_frame(0, 0, ABORT_COMMAND) if data else None
        cmd, index, sub = _HEAD.unpack_from(data)
        ccs = cmd >> 5
        if ccs == 4:  # the client aborts: nothing to answer
            return None
        try:
            if ccs == 1:  # initiate download
                if not cmd & 0x02:
                    raise SdoAbort(ABORT_COMMAND, "segmented download is not supported")
                size = 4 - ((cmd >> 2) & 3) if cmd & 0x01 else 4
                self.write(index, sub, bytes(data[4:4 + size]))
                return _HEAD.pack(0x60, index, sub) + b"\0\0\0\0"
            if ccs == 2:  # initiate upload
                value = self.read(index, sub)
                if len(value) > 4:
                    raise SdoAbort(ABORT_LENGTH, "segmented upload is not supported")
                n = 4 - len(value)
                return _HEAD.pack(0x43 | (n << 2), index, sub) + value + b"\0" * n
            raise SdoAbort(ABORT_COMMAND, f"command specifier {ccs}")
        except SdoAbort as exc:
            self.aborts.append((index, sub, exc.code))
            return abort_frame(index, sub, exc.code)
