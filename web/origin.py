"""Which browser pages may open the clinician UI's socket: the UI's own origins only.

A browser lets any web page open a WebSocket to any address and sends the page's ``Origin``
with it; viser accepts every connection, so a page from elsewhere could otherwise drive the UI
in the clinician's browser (cross-site WebSocket hijacking), or read it after re-pointing its
own name at the station (DNS rebinding). The allowed origins are named in advance: the UI's
port on the loopback names and on ``ui_host``, plus ``ui_allowed_origins`` (a reverse proxy).
A connection without an ``Origin`` is not from a browser page (a script on the machine) and
still needs a login.
"""

from __future__ import annotations

from collections.abc import Iterable

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
WILDCARD_HOSTS = ("0.0.0.0", "::", "")


def allowed_origins(ui_host: str, port: int, extra: Iterable[str] = ()) -> frozenset[str]:
    """The ``Origin`` values (``scheme://host:port``, lower case) the UI's socket accepts."""
    names = list(LOOPBACK_NAMES)
    if ui_host not in WILDCARD_HOSTS:
        names.append(f"[{ui_host}]" if ":" in ui_host else ui_host)
    own = {f"{scheme}://{name}:{port}" for name in names for scheme in ("http", "https")}
    return frozenset({*own, *(origin.rstrip("/").lower() for origin in extra)})


def origin_allowed(origin: str | None, allowed: frozenset[str]) -> bool:
    """Whether a connection that sent ``origin`` (None: none sent) may use the UI."""
    return origin is None or origin.rstrip("/").lower() in allowed
