"""``trocarpose listen``: subscribe to ``track --publish`` and check what arrives (LISTEN_HELP)."""

from __future__ import annotations

import contextlib
import json
import re
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, TextIO

import numpy as np

from ..errors import TrocarposeError, to_devnull
from .publish import DEFAULT_ADDRESS

LISTEN_HELP = """\
The robot side of `trocarpose track --publish`, for an integrator before the controller exists:
the frame lines as they come (stdout, or --out: the format of `track --out`), then a summary of
what was received against what the tracker says it sent (its end message's "frames": ZeroMQ's
slow joiner and a full receive queue drop lines without a word), of each line's age on arrival
(this host's clock minus the line's "read_wall_time_s": the pipeline's delay plus the network's;
across hosts the clocks must agree, e.g. by NTP or PTP), and of tracker restarts (a new "run_id").
Exit status: 0 after a clean end with every line received (or --max-frames); 1 after an end that
reports a failure or stop, lines missed, or --timeout seconds of silence; 2 for a bad address."""

# End reasons of a run that finished as it meant to (the rest: a failure or a stop)
CLEAN_ENDS = ("end of input", "max frames", "preview closed")


@dataclass
class ListenStats:
    """What a subscriber got: frame lines, error lines, ages [ms], runs and the end message."""

    frames: int = 0
    errors: int = 0
    other: int = 0  # JSON messages that are neither a frame line nor the end (not written)
    age_ms: list = field(default_factory=list)  # receive time - read_wall_time_s, per frame line
    runs: list = field(default_factory=list)  # run ids in the order they appeared (one per restart)
    restarts: int = 0  # a new run id, or frame numbers going back within one (a reused --run-id)
    run_frames: int = 0  # frame lines received since the last restart
    _last_frame: int | None = field(default=None, repr=False)
    end: dict | None = None  # the end message, if one came
    stopped: str | None = None  # why listening stopped without one

    def add(self, msg: dict, received_s: float) -> None:
        run = msg.get("run_id")
        run = None if run is None else str(run)  # shown as text, whatever a publisher put there
        frame = msg.get("frame")
        frame = frame if isinstance(frame, int) and not isinstance(frame, bool) else None
        new_run = run is not None and (not self.runs or self.runs[-1] != run)
        # the same --run-id after a crash and restart: its frame numbers start again
        back = (not new_run and frame is not None and self._last_frame is not None and frame <= self._last_frame)
        # lines without a run id (a tracker from before they had one) are run "?" from the first
        first = not self.runs and run is None and "frame" in msg
        if new_run or back or first:
            if self.runs:
                self.restarts += 1
            self.runs.append(run if run is not None else "?")
            self.run_frames = 0
        if "end" in msg:
            self.end = msg
            return
        if "frame" not in msg:
            self.other += 1
            return
        self._last_frame = frame if frame is not None else self._last_frame
        self.frames += 1
        self.run_frames += 1
        if "error" in msg:
            self.errors += 1
        t = msg.get("read_wall_time_s", msg.get("wall_time_s"))
        if isinstance(t, (int, float)) and np.isfinite(t):
            self.age_ms.append(1000.0 * (received_s - float(t)))

    @property
    def missed(self) -> int | None:
        """Frame lines the tracker's last run sent that did not arrive (None without its end)."""
        if self.end is None or not isinstance(self.end.get("frames"), int):
            return None
        return max(0, int(self.end["frames"]) - self.run_frames)

    def ok(self) -> bool:
        """A clean end, every line of its run received, and no run before it that vanished
        without an end (the listener stops at the first end it gets)."""
        return (self.end is not None and self.end.get("reason") in CLEAN_ENDS and not self.missed
                and not self.restarts)

    def summary(self) -> str:
        s = f"{self.frames} frame lines ({self.errors} with errors)"
        if self.restarts:
            s += (f" from {len(self.runs)} runs ({', '.join(self.runs)}: the tracker restarted "
                  f"{self.restarts} time{'s' if self.restarts > 1 else ''} without an end message, e.g. after a crash)")
        elif self.runs:
            s += f" from run {self.runs[0]}"
        if self.age_ms:
            a = np.asarray(self.age_ms)
            s += (f"; age on arrival (since the frame was read) median {np.median(a):.1f} ms, "
                  f"p99 {np.percentile(a, 99):.1f} ms, max {a.max():.1f} ms")
        if self.end is not None:
            s += f"; end: {self.end.get('reason')}, {self.end.get('frames')} frame lines sent"
            if self.missed:
                s += (f", {self.missed} of them not received (joined late, or a receive queue overflowed: "
                      "start the listener before the tracker, and read it faster)")
        else:
            s += f"; no end message ({self.stopped or 'still listening'})"
        return s


def check_limits(timeout_s: float | None, max_frames: int | None) -> None:
    if timeout_s is not None and not (np.isfinite(timeout_s) and timeout_s > 0):
        raise TrocarposeError(f"--timeout: must be a positive number of seconds, got {timeout_s}")
    if max_frames is not None and max_frames < 1:
        raise TrocarposeError(f"--max-frames: must be >= 1, got {max_frames}")


def listen(address: str = DEFAULT_ADDRESS, out: TextIO | Callable[[], TextIO] | None = None, *, timeout_s: float | None = None,
           max_frames: int | None = None, on_message: Callable[[dict], None] | None = None,
           on_connected: Callable[[], None] | None = None, context=None) -> ListenStats:
    """Subscribe to ``address`` and take messages until the end message, ``timeout_s`` seconds
    without one, ``max_frames`` frame lines, or a reader of stdout that closed it; frame lines go
    to ``out`` as received (one per line, flushed; a callable is called once connected, so that a
    refused address leaves a file as it was).  Raises TrocarposeError for an address that is not a
    publisher's or a message that is not a JSON object; Ctrl-C stops it (KeyboardInterrupt, with
    ``stats`` on the exception so that a caller can still summarise)."""
    import zmq

    from .publish import check_address

    check_limits(timeout_s, max_frames)
    address = check_address(address, connect=True)
    ctx = context or zmq.Context.instance()
    sock = ctx.socket(zmq.SUB)
    stats = ListenStats()
    try:
        if re.match(r"tcp://\[", address):  # an IPv6 literal: ZeroMQ's sockets are IPv4-only unless told
            sock.setsockopt(zmq.IPV6, 1)
        try:
            sock.connect(address)
        except zmq.ZMQError as exc:
            raise TrocarposeError(f"{address}: cannot connect ({exc})") from None
        sock.setsockopt_string(zmq.SUBSCRIBE, "")
        if callable(out) and not hasattr(out, "write"):
            out = out()
        if on_connected is not None:
            on_connected()
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        last = time.monotonic()
        while True:
            # short polls, so that Ctrl-C and the timeout are seen while nothing arrives
            if not poller.poll(200):
                if timeout_s is not None and time.monotonic() - last > timeout_s:
                    stats.stopped = f"nothing for {timeout_s:g} s"
                    return stats
                continue
            data = sock.recv()
            received = time.time()
            last = time.monotonic()
            try:
                text = data.decode("utf-8")
                msg = json.loads(text)
            except ValueError:  # UnicodeDecodeError included
                text = data[:60].decode("utf-8", "replace")
                raise TrocarposeError(f"{address}: a message is not JSON ({text[:60]!r}): is this a trocarpose "
                                      "track --publish stream?") from None
            if not isinstance(msg, dict):
                raise TrocarposeError(f"{address}: a message is not a JSON object ({text[:60]!r})")
            stats.add(msg, received)
            if on_message is not None:
                on_message(msg)
            if stats.end is not None:
                return stats
            if out is not None and "frame" in msg:
                try:
                    out.write(text + "\n")
                    out.flush()
                except BrokenPipeError:  # `listen | head -1`: the reader has what it wanted
                    stats.stopped = "the reader closed stdout"
                    if out is sys.stdout:
                        with contextlib.suppress(OSError, ValueError):  # else Python's exit fails flushing it
                            to_devnull(sys.stdout.fileno())
                    return stats
            if max_frames is not None and stats.frames >= max_frames:
                stats.stopped = f"{max_frames} frame lines"
                return stats
    except KeyboardInterrupt as exc:
        stats.stopped = "interrupted"
        exc.stats = stats
        raise
    finally:
        sock.close(linger=0)


def register_listen(subparsers) -> None:
    import argparse

    p = subparsers.add_parser(
        "listen", help="subscribe to `track --publish` and check the stream (lines, losses, age, restarts)",
        description=LISTEN_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("address", nargs="?", default=DEFAULT_ADDRESS, metavar="ADDR",
                   help=f"the publisher's address (default {DEFAULT_ADDRESS})")
    p.add_argument("--out", default="-", metavar="POSES.jsonl",
                   help="where the frame lines go ('-' = stdout, the default)")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="stop after S seconds without a message (default: wait for the end message)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="stop after N frame lines")
    p.add_argument("--quiet", action="store_true", help="no summary")
    p.set_defaults(func=cmd_listen)


def cmd_listen(args) -> int:
    from pathlib import Path

    opened = []

    def open_out():  # once connected: a refused address leaves an existing file as it was
        if args.out == "-":
            return sys.stdout
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        opened.append(open(args.out, "w"))
        return opened[0]

    try:
        said = None if args.quiet else (lambda: print(f"trocarpose listen: subscribed to {args.address}", file=sys.stderr))
        try:
            stats = listen(args.address, open_out, timeout_s=args.timeout, max_frames=args.max_frames,
                           on_connected=said)
        except KeyboardInterrupt as exc:
            if not args.quiet and getattr(exc, "stats", None) is not None:
                print(f"trocarpose listen: {exc.stats.summary()}", file=sys.stderr)
            raise
    finally:
        for f in opened:
            f.close()
    if not args.quiet:
        print(f"trocarpose listen: {stats.summary()}", file=sys.stderr)
    if stats.stopped == "the reader closed stdout":  # as `track --out - | head`
        return 0
    if stats.end is None and stats.stopped and stats.stopped.startswith("nothing for"):
        return 1  # the tracker went silent: for a controller, the same as a failure
    if stats.end is not None and not stats.ok():
        return 1
    return 0
