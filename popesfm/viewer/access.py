"""Who may talk to the viewer, and which files it opens: a browser page from another site must not read a
running viewer, and a report.json must not make it open files outside the run's images.

The viewer is a viser server (HTTP for the page, a WebSocket for the scene). A server on 127.0.0.1 is
still reachable from every web page open in the user's browser (``fetch`` and ``new WebSocket`` to
localhost), and a DNS name that resolves to 127.0.0.1 ("DNS rebinding") gets past a bind address alone.
So every request's handshake is checked before viser sees it:

* bound to loopback (the default): the ``Host`` header must name a loopback host, and an ``Origin``
  header, when the client sends one (browsers always do for WebSockets and cross-site fetches), must be a
  loopback origin;
* bound wider (``--host 0.0.0.0`` or an address: the user opened it to the network): any ``Host``, but an
  ``Origin`` must be the same origin as the ``Host`` it was sent to, so a page of another site still cannot
  use it.

Refused requests get ``403 Forbidden``. viser has no hook for this, so :func:`guarded_serve` wraps the
``process_request`` that viser hands to ``websockets.asyncio.server.serve`` while a server starts.

Files: :func:`view_image_path` resolves a view's name to an image file of the images folder (or the prompt
image the run was given), never anything else, whatever the report says.
"""

from __future__ import annotations

import contextlib
import http
import ipaddress
import socket
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

LOOPBACK_NAMES = ("localhost", "localhost.")
_patch_lock = threading.Lock()


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address, IPv6 with or without brackets) is this machine's loopback."""
    h = host.strip().strip("[]").lower()
    if h in LOOPBACK_NAMES or h.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def _split_host(value: str) -> tuple[str, int | None]:
    """``host[:port]`` of a Host header into (host, port); ``("", None)`` when it does not parse."""
    try:
        parts = urlsplit("//" + value.strip())
        return (parts.hostname or ""), parts.port
    except ValueError:
        return "", None


def refusal(bind_host: str, host_header: str | None, origin: str | None) -> str:
    """Why a request with these headers is refused by a viewer bound to ``bind_host``; "" when it is served."""
    host, host_port = _split_host(host_header or "")
    if not host:
        return "no Host header"
    if is_loopback(bind_host) and not is_loopback(host):
        return f"Host {host_header!r} is not this machine's loopback"
    if origin is None:
        return ""  # not a browser request from a page (curl, a Python client): no other site is involved
    if origin == "null":
        return "Origin 'null' (a sandboxed or local-file page)"
    try:
        o = urlsplit(origin)
        o_host, o_port = (o.hostname or ""), o.port
    except ValueError:
        return f"Origin {origin!r} does not parse"
    if is_loopback(bind_host):
        return "" if is_loopback(o_host) else f"Origin {origin!r} is another site"
    default = {"http": 80, "https": 443}.get(o.scheme)
    if o_host == host and (o_port or default) == (host_port or 80):
        return ""
    return f"Origin {origin!r} is not the viewer's own origin"


def _guard(bind_host: str, inner: Callable[..., Any] | None) -> Callable[..., Any]:
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    def process_request(connection: Any, request: Any) -> Any:
        why = refusal(bind_host, request.headers.get("Host"), request.headers.get("Origin"))
        if why:
            body = f"popesfm viewer: refused ({why})\n".encode()
            return Response(
                http.HTTPStatus.FORBIDDEN,
                "Forbidden",
                Headers({"Content-Type": "text/plain; charset=utf-8", "Content-Length": str(len(body))}),
                body,
            )
        return inner(connection, request) if inner is not None else None

    return process_request


@contextlib.contextmanager
def guarded_serve(bind_host: str) -> Iterator[None]:
    """While this is open, websocket servers started in this process check Host and Origin (see above).

    viser calls ``websockets.asyncio.server.serve`` from its own thread and returns once the server
    listens, so a ``ViserServer`` built inside this block is guarded for its whole life.
    """
    import websockets.asyncio.server as wss

    with _patch_lock:
        original = wss.serve

        class _Serve(original):  # type: ignore[misc, valid-type]
            def __init__(self, *args: Any, process_request: Any = None, **kwargs: Any) -> None:
                super().__init__(*args, process_request=_guard(bind_host, process_request), **kwargs)

        wss.serve = _Serve  # type: ignore[misc]
        try:
            yield
        finally:
            wss.serve = original  # type: ignore[misc]


def network_addresses() -> list[str]:
    """This machine's non-loopback IP addresses (best effort; no packet is sent)."""
    found: list[str] = []
    with contextlib.suppress(OSError):
        for info in socket.getaddrinfo(socket.gethostname(), None):
            found.append(str(info[4][0]))
    for family, probe in ((socket.AF_INET, "192.0.2.1"), (socket.AF_INET6, "2001:db8::1")):
        with contextlib.suppress(OSError), socket.socket(family, socket.SOCK_DGRAM) as s:
            s.connect((probe, 9))  # UDP connect picks the outgoing interface without sending anything
            found.append(str(s.getsockname()[0]))
    out: list[str] = []
    for a in found:
        if a not in out and not is_loopback(a) and not a.startswith("fe80"):
            out.append(a)
    return out


def view_image_path(report: dict[str, Any], name: str, prompt_name: str | None) -> Path | None:
    """The image file of view ``name`` of a run with ``report`` (``images_dir``, ``prompt.path``), or
    ``None``: only an image file of the images folder (or the prompt image the run was given) is ever
    opened, whatever the report says."""
    from ..io import IMAGE_EXTENSIONS

    if name == prompt_name and report["prompt"].get("path"):
        path = Path(report["prompt"]["path"])
    elif report.get("images_dir") and name and Path(name).name == name and name not in (".", ".."):
        path = Path(report["images_dir"]) / name
    else:
        return None
    if path.suffix.lower() not in IMAGE_EXTENSIONS:
        return None
    try:
        real = path.resolve(strict=True)
    except (OSError, RuntimeError):
        return None
    if name != prompt_name and not real.is_relative_to(Path(report["images_dir"]).resolve()):
        return None  # a link in the images folder that leads elsewhere
    return real if real.is_file() else None
