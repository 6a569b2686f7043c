"""`hil decode FILE`: a CAN capture (candump -l, or any log python-can reads) back into cycles.

Each SYNC opens a cycle; the TPDOs after it carry the encoder counts sampled at that SYNC, and the
RPDOs after them the torque codes computed from those counts. The result is the same commands and
counts that the controller recorded, taken from the wire by tools we did not write.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from . import canopen_schedule as cs

DECODED_DTYPE = np.dtype([("k", "<u4"), ("t", "<f8"), ("enc_x", "<i4"), ("enc_y", "<i4"),
                          ("cmd_x", "<i2"), ("cmd_y", "<i2"), ("statusword_x", "<u2"), ("statusword_y", "<u2")])


def decode_capture(path: str | Path, profile: str = "fd", node_ids=None) -> tuple[np.ndarray, dict]:
    """Cycles (DECODED_DTYPE) of a capture, and counts of the other frames seen."""
    import can

    prof = cs.make_profile(profile, node_ids)
    tpdo, rpdo = set(prof.tpdo_cob_ids), set(prof.rpdo_cob_ids)
    rows = []
    cur = None
    commanded: set[int] = set()
    other = {"emcy": 0, "sdo": 0, "nmt": 0, "heartbeat": 0, "unknown": 0, "bad_length": 0}
    try:
        reader = can.LogReader(str(path))
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read as a CAN log: {exc}") from None
    # Causal order is timestamp order: with several receivers, the kernel can queue a drive's
    # answer in candump's socket before the SYNC it answers (seen on vcan with 2 CPUs), but each
    # frame carries the time it entered the bus.
    for msg in sorted(reader, key=lambda m: m.timestamp):
        cid, data = msg.arbitration_id, bytes(msg.data)
        if cid == cs.SYNC:
            if cur is not None:
                rows.append(tuple(cur))
            cur = [len(rows), msg.timestamp, 0, 0, 0, 0, 0, 0]
            commanded = set()  # the first RPDO per axis after a SYNC is the cycle's command
        elif cid in tpdo or cid in rpdo:
            if cur is None:
                continue  # frames before the first SYNC belong to no cycle
            try:
                if cid in tpdo:
                    axis, sw, pos = prof.decode_tpdo(cid, data)
                    if axis is None:
                        cur[2], cur[3] = pos
                        cur[6], cur[7] = sw
                    else:
                        cur[2 + axis] = pos
                        cur[6 + axis] = sw
                elif cid not in commanded:
                    commanded.add(cid)
                    axis, cw, tq = prof.decode_rpdo(cid, data)
                    if axis is None:
                        cur[4], cur[5] = tq
                    else:
                        cur[4 + axis] = tq
            except cs.FrameError:
                other["bad_length"] += 1
        elif cs.EMCY_BASE < cid < cs.EMCY_BASE + 0x80:
            other["emcy"] += 1
        elif 0x580 <= cid < 0x680:
            other["sdo"] += 1
        elif cid == cs.NMT:
            other["nmt"] += 1
        elif 0x700 <= cid < 0x780:
            other["heartbeat"] += 1
        else:
            other["unknown"] += 1
    if cur is not None:
        rows.append(tuple(cur))
    return np.array(rows, DECODED_DTYPE), other


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("capture", help="candump -l log (or .asc/.blf/.csv/.trc python-can reads)")
    p.add_argument("--profile", choices=("classical", "fd"), default="fd")
    p.add_argument("--nodes", default=None, help="node IDs, comma separated")
    p.add_argument("--csv", default=None, help="write the cycles to this CSV file")


def run(args) -> int:
    nodes = [int(n, 0) for n in args.nodes.split(",")] if args.nodes else None
    rows, other = decode_capture(args.capture, args.profile, nodes)
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(DECODED_DTYPE.names)
            w.writerows(rows.tolist())
    print(f"{args.capture}: {rows.size} cycles; other frames: "
          + ", ".join(f"{k} {v}" for k, v in other.items()))
    for r in rows[:3].tolist() + ([None] if rows.size > 6 else []) + rows[-3:].tolist() if rows.size else []:
        print("  ..." if r is None else "  k={} enc=({}, {}) cmd=({}, {})".format(r[0], r[2], r[3], r[4], r[5]))
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="hil decode")
    add_arguments(p)
    sys.exit(run(p.parse_args()))
