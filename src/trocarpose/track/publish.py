"""Publish the per-frame JSON over ZeroMQ PUB (``trocarpose track --publish``).

Safe by default: the socket binds to the loopback interface (``tcp://127.0.0.1:5555``) unless the
user names another address.  Binding to every interface (``0.0.0.0``, ``*``, ``::``) would expose
the robot's pose stream to the whole network, so it is refused unless ``allow_any=True``
(``--publish-any``); what was bound is checked, so ``tcp://0:PORT`` is refused too.  A slow
subscriber never stalls tracking, but it gets the frames late: beyond the PUB socket's high-water
mark (``hwm``, 100 frames) the kernel's TCP buffers and the subscriber's own receive queue (RCVHWM,
1000 by default) hold thousands of frames, which arrive seconds after they were sent (21 s after
the tracker had exited, in a test).  A controller that acts on the newest pose should subscribe
with ``zmq.CONFLATE`` (keep only the last message) and compare each message's ``"wall_time_s"``
(the host's Unix time when it was sent) with its own clock.

The stream's last message is its end (see :mod:`trocarpose.track.stream`): ``{"end": true,
"reason": ..., "frames": N, ...}``, with no ``"frame"`` or ``"trocars"`` key.  :meth:`ZmqPublisher.close`
waits (up to a second) until what is queued, the end included, has left the socket, so that a
``track`` run that ends and exits at once still delivers it to a subscriber that lags behind.

PUB/SUB is fire-and-forget, and ZeroMQ's *slow joiner* applies: a subscriber gets only what is
sent after its connection (and subscription) has reached the publisher, a few milliseconds after
``connect``.  One that connects late misses the frames before; one that connects after the end
gets nothing at all.  ``track`` binds the socket before its models load, so a subscriber started
first (or during the load) gets the first frames.  Likewise a subscriber more than ``hwm``
messages behind loses what finds its queue full, the end message included.  So treat a silence
longer than a few frame periods as "the tracker stopped" too, and compare the end message's
``"frames"`` with the frame lines received to see how many were missed.

Subscriber example (CONFLATE before connect: the newest message only)::

    import json, zmq; s = zmq.Context().socket(zmq.SUB); s.setsockopt(zmq.CONFLATE, 1)
    s.connect("tcp://127.0.0.1:5555"); s.setsockopt_string(zmq.SUBSCRIBE, "")
    while "end" not in (msg := json.loads(s.recv_string())):
        print(msg["frame"], msg["trocars"])
    print("tracker stopped:", msg["reason"])
"""

from __future__ import annotations

import re
import time

from ..errors import TrocarposeError

DEFAULT_ADDRESS = "tcp://127.0.0.1:5555"


def _endpoint_host(endpoint: str) -> str | None:
    m = re.fullmatch(r"tcp://(\[[^\]]*\]|[^:]+):\d+", endpoint or "")
    return None if not m else m.group(1).strip("[]")


def _is_unspecified(host: str) -> bool:
    import ipaddress

    try:
        return ipaddress.ip_address(host).is_unspecified
    except ValueError:
        return host == "*"
_WILDCARDS = {"*", "0.0.0.0", "::", "[::]", "[*]"}


def check_address(address: str, allow_any: bool = False, connect: bool = False) -> str:
    """Validate a ZeroMQ bind address; refuse every-interface binds unless ``allow_any``.  With
    ``connect`` (a subscriber's, ``trocarpose listen``): a publisher's address, whose host must
    resolve and cannot be a wildcard."""
    address = str(address).strip()
    what = address if connect else f"--publish {address}"
    m = re.fullmatch(r"(tcp|ipc|inproc)://(.+)", address)
    if not m:
        raise TrocarposeError(f"{what}: expected tcp://HOST:PORT (e.g. {DEFAULT_ADDRESS}), ipc://PATH or inproc://NAME")
    if m.group(1) == "tcp":
        hp = re.fullmatch(r"(\[[^\]]*\]|[^:]+):(\d+|\*)", m.group(2))
        if not hp:
            raise TrocarposeError(f"{what}: expected tcp://HOST:PORT")
        host = hp.group(1)
        if hp.group(2) == "*" and connect:
            raise TrocarposeError(f"{what}: a subscriber connects to one port: the one `track --publish` said")
        if hp.group(2) != "*" and not 1 <= int(hp.group(2)) <= 65535:  # ZeroMQ wraps larger numbers silently
            raise TrocarposeError(f"{what}: port {hp.group(2)} is not in 1-65535")
        if connect:
            if host in _WILDCARDS:
                raise TrocarposeError(f"{what}: {host} is every interface, not a host to connect to; "
                                      "give the publisher's, e.g. tcp://127.0.0.1:PORT")
            import socket

            try:
                socket.getaddrinfo(host.strip("[]"), None)
            except (OSError, UnicodeError):  # ZeroMQ would retry it silently for ever
                raise TrocarposeError(f"{what}: the host {host} cannot be resolved") from None
        elif host in _WILDCARDS and not allow_any:
            raise TrocarposeError(
                f"--publish {address}: binds to every network interface; use tcp://127.0.0.1:PORT, "
                "a specific interface address, or add --publish-any to really expose the stream"
            )
    return address


class ZmqPublisher:
    """A bound PUB socket sending one string per frame (and, from ``run_stream``, the end)."""

    def __init__(self, address: str = DEFAULT_ADDRESS, allow_any: bool = False, hwm: int = 100):
        import zmq

        self.address = check_address(address, allow_any)
        # A context of its own, terminated by close(): ZeroMQ sends from a background thread, and
        # only terminating the context waits for it (LINGER alone does not keep a process that
        # exits right after close from dropping what is still queued, the end message included).
        # inproc:// subscribers must share the publisher's context: the process-wide one, not
        # terminated (an in-process subscriber has no exit to outlive).
        self._own_ctx = not self.address.startswith("inproc://")
        self._ctx = zmq.Context() if self._own_ctx else zmq.Context.instance()
        self._closed = False
        self._sock = self._ctx.socket(zmq.PUB)
        self._sock.setsockopt(zmq.SNDHWM, int(hwm))
        if self.address.startswith("tcp://["):  # an IPv6 literal: ZeroMQ's sockets are IPv4-only unless told
            self._sock.setsockopt(zmq.IPV6, 1)
        self._sock.setsockopt(zmq.LINGER, 0)
        try:
            self._sock.bind(self.address)
        except zmq.ZMQError as exc:
            self._sock.close()
            if self._own_ctx:
                self._ctx.term()
            raise TrocarposeError(f"--publish {self.address}: cannot bind ({exc})") from None
        self._zmq = zmq
        self.endpoint = self._sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.bound_at = time.monotonic()
        # what was bound, not what was typed: tcp://0:5555 or tcp://000.0.0.0:5555 listen on every
        # interface too
        host = _endpoint_host(self.endpoint)
        if host is not None and not allow_any and _is_unspecified(host):
            self.close(0)
            raise TrocarposeError(
                f"--publish {self.address}: binds to every network interface ({self.endpoint}); use "
                "tcp://127.0.0.1:PORT, a specific interface address, or add --publish-any to really expose the stream")

    def settle(self, seconds: float = 0.5) -> None:
        """Wait until ``seconds`` after the bind: a subscriber that was waiting reconnects (every
        ~0.1 s) and subscribes only then, so a message sent at once after the bind (a start-up
        failure's end) would reach nobody."""
        left = seconds - (time.monotonic() - self.bound_at)
        if left > 0:
            time.sleep(left)

    def send(self, line: str) -> None:
        try:
            self._sock.send_string(line, flags=self._zmq.NOBLOCK)
        except self._zmq.Again:
            pass  # no room: drop this frame rather than stall the tracker

    def close(self, linger_ms: int = 1000) -> None:
        """Close, giving queued messages up to ``linger_ms`` to leave (the last frames and the end
        message of a short or fast-failing stream would otherwise be dropped with the socket).
        Returns as soon as they have left (at once, normally), at the latest after ``linger_ms``."""
        if self._closed:
            return
        self._closed = True
        self._sock.setsockopt(self._zmq.LINGER, int(linger_ms))
        self._sock.close()
        if self._own_ctx:
            self._ctx.term()  # waits (up to the linger) until the I/O thread has sent the queue

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
