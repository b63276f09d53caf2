"""The page's TCP port: a fixed default people can bookmark, and the next free one when it is taken.

``mopp web`` and ``mopp demo --web`` listen on :data:`DEFAULT_PORT` (8321). When another program (or a
second demo) holds it, the next of :data:`FALLBACK_PORTS` ports is tried, then any free port; the URL
actually bound is printed first, so nothing has to be guessed. A port given explicitly (``--port``) is
taken as it is or refused with one line: the user asked for that one.

The socket is bound before anything else starts, so ``mopp demo --web`` can print its URL at once and
serve the page from that socket as soon as the bus is up (connections wait in the listen backlog meanwhile).
"""

from __future__ import annotations

import socket

DEFAULT_PORT = 8321
FALLBACK_PORTS = 9  # 8322..8330, then any free port


class PortError(OSError):
    """No port could be bound; the message says which and why, in one line."""


def _bound(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        # Not SO_REUSEPORT: a second server must see the port as taken. SO_REUSEADDR only skips TIME_WAIT.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(128)
    except OSError:
        sock.close()
        raise
    sock.setblocking(False)
    return sock


def listen(host: str, port: int | None) -> socket.socket:
    """A listening socket on ``host``: ``port`` exactly, or (``port`` None) the default or a fallback.

    >>> first = listen("127.0.0.1", None)
    >>> second = listen("127.0.0.1", None)  # the default is taken: the next free one
    >>> first.getsockname()[1] != second.getsockname()[1]
    True
    >>> first.close(); second.close()
    """
    if port is not None:
        try:
            return _bound(host, port)
        except OSError as exc:
            raise PortError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None
    last: OSError | None = None
    for candidate in [*range(DEFAULT_PORT, DEFAULT_PORT + FALLBACK_PORTS + 1), 0]:
        try:
            return _bound(host, candidate)
        except OSError as exc:
            last = exc
    raise PortError(f"cannot serve on {host}: {getattr(last, 'strerror', None) or last}")


def url_of(sock: socket.socket) -> str:
    """``http://host:port/`` of a bound socket (IPv6 hosts in brackets)."""
    host, port = sock.getsockname()[:2]
    return f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"
