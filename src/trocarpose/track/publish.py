"""Publish the per-frame JSON over ZeroMQ PUB (``trocarpose track --publish``).

Safe by default: the socket binds to the loopback interface (``tcp://127.0.0.1:5555``) unless the
user names another address.  Binding to every interface (``0.0.0.0``, ``*``, ``::``) would expose
the robot's pose stream to the whole network, so it is refused unless ``allow_any=True``
(``--publish-any``).  A slow subscriber never stalls tracking: PUB drops messages beyond the
high-water mark (``hwm``, 100 frames).

Subscriber example::

    import zmq; s = zmq.Context().socket(zmq.SUB); s.connect("tcp://127.0.0.1:5555")
    s.setsockopt_string(zmq.SUBSCRIBE, ""); print(s.recv_string())
"""

from __future__ import annotations

import re

from ..errors import TrocarposeError

DEFAULT_ADDRESS = "tcp://127.0.0.1:5555"
_WILDCARDS = {"*", "0.0.0.0", "::", "[::]", "[*]"}


def check_address(address: str, allow_any: bool = False) -> str:
    """Validate a ZeroMQ bind address; refuse every-interface binds unless ``allow_any``."""
    address = str(address).strip()
    m = re.fullmatch(r"(tcp|ipc|inproc)://(.+)", address)
    if not m:
        raise TrocarposeError(f"--publish {address}: expected tcp://HOST:PORT (e.g. {DEFAULT_ADDRESS}), ipc://PATH or inproc://NAME")
    if m.group(1) == "tcp":
        hp = re.fullmatch(r"(\[[^\]]*\]|[^:]+):(\d+|\*)", m.group(2))
        if not hp:
            raise TrocarposeError(f"--publish {address}: expected tcp://HOST:PORT")
        host = hp.group(1)
        if hp.group(2) != "*" and not 1 <= int(hp.group(2)) <= 65535:  # ZeroMQ wraps larger numbers silently
            raise TrocarposeError(f"--publish {address}: port {hp.group(2)} is not in 1-65535")
        if host in _WILDCARDS and not allow_any:
            raise TrocarposeError(
                f"--publish {address}: binds to every network interface; use tcp://127.0.0.1:PORT, "
                "a specific interface address, or add --publish-any to really expose the stream"
            )
    return address


class ZmqPublisher:
    """A bound PUB socket sending one string per frame."""

    def __init__(self, address: str = DEFAULT_ADDRESS, allow_any: bool = False, hwm: int = 100):
        import zmq

        self.address = check_address(address, allow_any)
        self._ctx = zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.PUB)
        self._sock.setsockopt(zmq.SNDHWM, int(hwm))
        self._sock.setsockopt(zmq.LINGER, 0)
        try:
            self._sock.bind(self.address)
        except zmq.ZMQError as exc:
            self._sock.close()
            raise TrocarposeError(f"--publish {self.address}: cannot bind ({exc})") from None
        self._zmq = zmq
        self.endpoint = self._sock.getsockopt_string(zmq.LAST_ENDPOINT)

    def send(self, line: str) -> None:
        try:
            self._sock.send_string(line, flags=self._zmq.NOBLOCK)
        except self._zmq.Again:
            pass  # no room: drop this frame rather than stall the tracker

    def close(self, linger_ms: int = 1000) -> None:
        """Close, giving queued messages up to ``linger_ms`` to leave (the last frames of a short
        or fast-failing stream would otherwise be dropped with the socket)."""
        self._sock.setsockopt(self._zmq.LINGER, int(linger_ms))
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
