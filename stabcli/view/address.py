"""Where the view listens: ``--view [HOST:PORT]`` parsed, and who may watch.

The default binds to the loopback interface only: nobody else on the
network can reach it. Any other host must be named, and then the view is
guarded by a random token that the printed URL carries (``?token=...``), so
opening that URL just works while the same page without it shows nothing.
"""

from __future__ import annotations

import ipaddress
import secrets
from dataclasses import dataclass

from ..errors import StabError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
LOOPBACK_NAMES = ("localhost",)


@dataclass(frozen=True)
class ViewAddress:
    """A host (name or IP, IPv6 without brackets) and a TCP port (0: any free port)."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT

    def __post_init__(self) -> None:
        if not self.host:
            raise StabError("the view needs a host (e.g. 127.0.0.1 or 0.0.0.0)")
        if not 0 <= self.port <= 65535:
            raise StabError(f"{self.port}: a port is between 0 and 65535")

    @property
    def loopback(self) -> bool:
        """Only this machine can connect (127.0.0.0/8, ::1 or localhost)."""
        return is_loopback(self.host)

    def __str__(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"


def is_loopback(host: str) -> bool:
    if host.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it resolves to something reachable from elsewhere
        return False


def parse_address(text: str | None) -> ViewAddress:
    """``HOST:PORT``, ``HOST`` (port 8765), ``:PORT`` (loopback) or ``[IPv6]:PORT``; None gives the default.

    A bare number is refused rather than guessed: in ``stabilize --view 0 ...``
    it is more likely the camera than a port.
    """
    if text is None:
        return ViewAddress()
    text = text.strip()
    if text.isdigit():
        raise StabError(f"{text!r}: give the view's address as HOST:PORT or :PORT (e.g. :{DEFAULT_PORT})")
    if text.startswith("["):
        host, sep, rest = text[1:].partition("]")
        if not sep or (rest and not rest.startswith(":")):
            raise StabError(f"{text!r}: an IPv6 address is written [ADDRESS]:PORT")
        port_text = rest[1:] if rest else ""
    elif text.count(":") > 1:  # a bare IPv6 address, no port
        host, port_text = text, ""
    else:
        host, _, port_text = text.partition(":")
    host = host or DEFAULT_HOST
    if not port_text:
        return ViewAddress(host, DEFAULT_PORT)
    if not port_text.isdigit():
        raise StabError(f"{text!r}: {port_text!r} is not a port number (HOST:PORT, e.g. 0.0.0.0:{DEFAULT_PORT})")
    return ViewAddress(host, int(port_text))


def view_url(host: str, port: int, token: str | None = None) -> str:
    """The URL to open: this machine's name for a wildcard bind, and the token when there is one."""
    if host in ("0.0.0.0", "::", ""):
        import socket

        host = socket.gethostname()
    shown = f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}/" + (f"?token={token}" if token else "")


def token_for(address: ViewAddress, token: str | None = None) -> str | None:
    """The token a view at ``address`` requires: the one given, else a new one off the loopback, else none."""
    if token is None and not address.loopback:
        return new_token()
    return token


def new_token() -> str:
    """A random URL-safe token (128 bits): guessing it is out of reach."""
    return secrets.token_urlsafe(16)
