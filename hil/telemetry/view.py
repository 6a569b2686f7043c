"""`hil view`: watch a run live in a browser tool, Rerun's web viewer or Foxglove/Lichtblick, or a
finished (or cut-short) recording in Rerun.

  hil view --rerun [--run ID] [--port 9090] [--connect EP]     live, Rerun web viewer
  hil view --foxglove [--run ID] [--port 8765] [--connect EP]  live, Foxglove WebSocket server
  hil view RECORDING.mcap --rerun                              a recording, no hub needed

The view is a separate process: a zenoh client of the run's hub that subscribes through bounded
RingChannels (hil.telemetry.views.pipeline), so it can attach and detach at any time and a slow
view, browser or client never slows the run. Without --run it waits for the newest live run
(and for the hub to come up). It decimates each role to at most --rate points per second per
signal (default 1000: per 2 ms bin the minimum and the maximum, so peaks survive); the recording
keeps the full rate. Everything listens on 127.0.0.1 unless --host gives another address.
"""
from __future__ import annotations

import argparse
import ipaddress
import signal
import sys
import time
from pathlib import Path

from hil.command import module_main
from hil.errors import ConfigError, RecordingError, TelemetryError
from hil.extras import require
from hil.telemetry.session import DEFAULT_ENDPOINT, client_config, open_session
from hil.telemetry.views.decimate import DEFAULT_RATE_HZ, bin_width

TICK_S = 0.2          # how often the rings are drained and the batches sent (5 per second)
END_DRAIN_S = 0.5     # after the roles' end, keep draining this long before closing the bins
LOOK_AGAIN_S = 0.1    # waiting for a hub or a run: a short lockstep run is over in a second or two
LOOPBACK = ("127.0.0.1", "::1", "localhost")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", nargs="?", default=None,
                   help="a recording.mcap to show instead of a live run (Rerun only; no hub needed)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--rerun", action="store_true", help="serve Rerun's web viewer (from the rerun-sdk wheel)")
    which.add_argument("--foxglove", action="store_true",
                       help="serve a Foxglove WebSocket server (Foxglove, Lichtblick 1.23+)")
    p.add_argument("--run", dest="run_id", default=None, help="run id (default: the newest live run)")
    p.add_argument("--connect", nargs="+", action="extend", default=None, metavar="EP",
                   help=f"hub endpoint(s) (default {DEFAULT_ENDPOINT}; loopback only)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address the view's servers listen on (default 127.0.0.1: this machine only; give "
                        "this machine's address, or 0.0.0.0, to let other machines connect)")
    p.add_argument("--port", type=int, default=None,
                   help="the port the browser or client connects to: Rerun's web viewer (default 9090) or the "
                        "Foxglove server (default 8765); 0 picks a free one")
    p.add_argument("--grpc-port", type=int, default=None, help="Rerun: the data (gRPC) port (default 9876)")
    p.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ,
                   help=f"points per second per signal and role at most (default {DEFAULT_RATE_HZ:g}: "
                        "min and max of each 2 ms bin)")
    p.add_argument("--save", default=None, metavar="FILE.rrd",
                   help="Rerun: also write what is shown to this .rrd file (opens in any Rerun viewer)")
    p.add_argument("--memory-limit", default=None,
                   help="Rerun: memory the gRPC server keeps for late viewers (default 256MiB)")
    p.add_argument("--backlog", type=int, default=None,
                   help="Foxglove: messages buffered per client before the oldest are dropped (default 1024)")
    p.add_argument("--wait", type=float, default=None, metavar="S",
                   help="give up after S seconds without a hub or a run (default: wait)")
    p.add_argument("--exit-after", type=float, default=None, metavar="S",
                   help="stop serving after S seconds (default: until Ctrl-C)")


def _check(args) -> float:
    try:
        bin_s = bin_width(args.rate)
    except ValueError as exc:
        raise ConfigError(f"--rate: {exc}") from None
    host = str(args.host)
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise ConfigError(f"--host: {host!r} is not an IP address (e.g. 127.0.0.1, or this machine's "
                              "address to let other machines connect)") from None
    for name in ("port", "grpc_port"):
        v = getattr(args, name)
        if v is not None and not (0 <= v <= 65535):
            raise ConfigError(f"--{name.replace('_', '-')}: {v} is not a port number")
    if args.backlog is not None and args.backlog < 1:
        raise ConfigError(f"--backlog: {args.backlog} must be at least 1")
    if args.recording and args.foxglove:
        raise ConfigError("--foxglove shows live runs; Foxglove and Lichtblick open a recording.mcap directly "
                          "(with the layout hil/telemetry/layouts/hil-view.json); use --rerun to view it here")
    if args.save and not args.rerun:
        raise ConfigError("--save writes a Rerun .rrd file: it goes with --rerun")
    if args.save and not Path(args.save).resolve().parent.is_dir():
        raise ConfigError(f"--save: the directory of {args.save} does not exist")
    if args.recording and (args.run_id or args.connect):
        raise ConfigError("give a recording or --run/--connect, not both")
    if args.connect:
        client_config(list(args.connect))  # loopback or unix socket only, checked before any server starts
    return bin_s


def _say(text: str) -> None:
    print(f"hil view: {text}", flush=True)


def _make_sink(args, run_id: str, bin_s: float, info: dict | None, web_viewer: bool = True):
    if args.host not in LOOPBACK:
        _say(f"listening on {args.host}: other machines can connect")
    if args.rerun:
        from hil.telemetry.views import rerun_view as rv

        sink = rv.RerunSink(run_id, bin_s, host=args.host,
                            web_port=rv.DEFAULT_WEB_PORT if args.port is None else args.port,
                            grpc_port=rv.DEFAULT_GRPC_PORT if args.grpc_port is None else args.grpc_port,
                            memory_limit=rv.check_memory_limit(args.memory_limit or rv.DEFAULT_MEMORY_LIMIT),
                            web_viewer=web_viewer, info=info, save=args.save)
        _say(f"rerun web viewer at {sink.url}")
        return sink
    from hil.telemetry.views import foxglove_view as fv

    sink = fv.FoxgloveSink(run_id, bin_s, host=args.host, port=fv.DEFAULT_PORT if args.port is None else args.port,
                           backlog=fv.DEFAULT_BACKLOG if args.backlog is None else args.backlog, info=info)
    _say(f"foxglove server at {sink.url} (protocol foxglove.sdk.v1; layout "
         f"{Path(__file__).parent / 'layouts' / 'hil-view.json'})")
    return sink


class _Stop:
    def __init__(self):
        self.stop = False

    def __call__(self, signum, frame):
        self.stop = True


def _serve(stop: _Stop, deadline: float | None) -> None:
    while not stop.stop and (deadline is None or time.monotonic() < deadline):
        time.sleep(TICK_S)


def _run_recording(args, bin_s: float, stop: _Stop, deadline: float | None) -> int:
    from hil.telemetry.recording import read_recording
    from hil.telemetry.views.pipeline import Pipeline, feed_recording

    path = Path(args.recording)
    rec = read_recording(path)
    n = {r: int(a.size) for r, a in rec.rows.items()}
    if not any(n.values()):
        raise RecordingError(f"{path}: a recording of this bench, but it holds no cycles")
    info = rec.info or {}
    run_id = str(info.get("run_id") or path.parent.name or path.stem)
    sink = _make_sink(args, run_id, bin_s, info)
    pipeline = Pipeline([sink], bin_s, period=info.get("period"))
    sink.set_run(run_id, info)
    try:
        feed_recording(pipeline, rec)
        state = "complete" if rec.complete else f"cut short ({rec.error or 'no footer'})"
        _say(f"showing {path}: run {run_id}, {n.get('controller', 0)} controller and {n.get('plant', 0)} plant "
             f"samples, {len(rec.events)} events; recording {state}. Ctrl-C to stop.")
        _serve(stop, deadline)
    finally:
        pipeline.close()
    return 0


def _open_hub(endpoints: list[str], stop: _Stop, give_up: float | None):
    said = False
    while True:
        try:
            return open_session("client", endpoints)
        except TelemetryError:
            if give_up is not None and time.monotonic() >= give_up:
                raise
            if not said:
                _say(f"waiting for a hub at {', '.join(endpoints)}")
                said = True
        if stop.stop:
            return None
        time.sleep(LOOK_AGAIN_S)


def _run_live(args, bin_s: float, stop: _Stop, deadline: float | None) -> int:
    from hil.telemetry.monitor import discover_run, query_info
    from hil.telemetry.views.pipeline import LiveSource, Pipeline, feed_live

    give_up = None if args.wait is None else time.monotonic() + args.wait
    endpoints = args.connect or [DEFAULT_ENDPOINT]
    # the servers come up first, so that a browser can be pointed at them before the run starts
    sink = _make_sink(args, args.run_id, bin_s, None)
    pipeline = Pipeline([sink], bin_s)
    if hasattr(sink, "stats_source"):
        sink.stats_source = lambda: pipeline.stats
    session = source = None
    try:
        session = _open_hub(endpoints, stop, give_up)
        if session is None:
            return 0
        run_id = args.run_id
        if run_id is None:
            _say("waiting for a live run")
            while run_id is None and not stop.stop:
                run_id = discover_run(session, timeout=0.5)
                if run_id is None:
                    if give_up is not None and time.monotonic() >= give_up:
                        raise TelemetryError(f"no live run on the hub at {', '.join(endpoints)} "
                                             f"in {args.wait:g} s")
                    time.sleep(LOOK_AGAIN_S)
            if run_id is None:
                return 0
        # subscribe first, then ask for the info: no sample is missed while the query runs
        source = LiveSource(session, run_id)
        info = query_info(session, run_id, timeout=1.0) or {}
        sink.set_run(run_id, info)
        if isinstance(info.get("period"), (int, float)):
            pipeline.clock.period = float(info["period"])
        _say(f"watching run {run_id}. Ctrl-C to stop.")
        ended_at = None
        done = False
        while not stop.stop and (deadline is None or time.monotonic() < deadline):
            t0 = time.monotonic()
            if not done:
                feed_live(pipeline, source)
                if ended_at is None and source.ended():
                    ended_at = t0
                if ended_at is not None and t0 - ended_at >= END_DRAIN_S:
                    feed_live(pipeline, source)
                    pipeline.flush()
                    done = True
                    st = pipeline.stats
                    _say(f"run {run_id} ended: received {st.received['controller']} controller and "
                         f"{st.received['plant']} plant samples, missed {st.gaps['controller']} / "
                         f"{st.gaps['plant']} here; still serving. Ctrl-C to stop.")
            time.sleep(max(0.0, TICK_S - (time.monotonic() - t0)))
        if not done and source is not None:
            feed_live(pipeline, source)
            pipeline.flush()
    finally:
        if source is not None:
            source.close()
        st = pipeline.stats
        _say(f"stopped: received {st.received['controller']} controller and {st.received['plant']} plant samples, "
             f"missed {st.gaps['controller']} / {st.gaps['plant']} here, {st.events} events; {sink.summary()}")
        pipeline.close()
        if session is not None:
            session.close()
    return 0


def run(args) -> int:
    require("views", "hil view")
    bin_s = _check(args)
    stop = _Stop()
    old = signal.signal(signal.SIGTERM, stop)
    deadline = None if args.exit_after is None else time.monotonic() + args.exit_after
    try:
        if args.recording:
            return _run_recording(args, bin_s, stop, deadline)
        return _run_live(args, bin_s, stop, deadline)
    except KeyboardInterrupt:
        return 0
    finally:
        signal.signal(signal.SIGTERM, old)


def main(argv: list[str] | None = None) -> int:
    return module_main("hil view", __doc__.split("\n\n")[0], add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
