"""Local pages other web pages cannot use: the label and live servers' guard.

Any page open in the user's browser can send requests to 127.0.0.1: a text/plain POST needs no CORS preflight,
and DNS rebinding lets a foreign page read answers under its own host name. So each server makes a random token at
start (the printed URL carries it) and answers only requests that carry it, whose ``Host`` is the address it listens
on, whose ``Origin`` (when sent) is its own, and whose POST bodies are ``application/json`` (Jupyter's answer to the
same problem: a token in the URL, Host and Origin checked).
"""

from __future__ import annotations

import logging
import secrets
import sys
from dataclasses import dataclass, field
from urllib.parse import parse_qs, urlsplit

from .errors import ColonMapperError

logger = logging.getLogger(__name__)

#: the addresses that mean this machine only
LOOPBACK = ("127.0.0.1", "localhost", "::1")
TOKEN_HEADER = "X-ColonMapper-Token"


@dataclass
class PageGuard:
    """The checks one local server applies to every request (:meth:`refusal`), and the URL it prints."""

    host: str
    port: int = 0
    token: str = field(default_factory=lambda: secrets.token_urlsafe(24))

    def bound(self, port: int) -> None:
        """The port the server got (``port=0`` asks for any free one)."""
        self.port = int(port)

    @property
    def names(self) -> set[str]:
        """The Host header values that name this server."""
        hosts = {self.host} | (set(LOOPBACK) if self.host in LOOPBACK else set())
        return {f"[{h}]:{self.port}" if ":" in h else f"{h}:{self.port}" for h in hosts}

    def url(self, path: str = "/") -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}{path}?token={self.token}"

    def refusal(self, method: str, path: str, headers) -> tuple[int, str] | None:
        """(status, reason) when the request must be refused, else None."""
        if headers.get("Host", "") not in self.names:
            return 403, "foreign Host"
        origin = headers.get("Origin")
        if origin is not None and origin.removeprefix("http://") not in self.names:
            return 403, "foreign Origin"
        given = headers.get(TOKEN_HEADER) or (parse_qs(urlsplit(path).query).get("token") or [""])[0]
        if not secrets.compare_digest(given.encode(), self.token.encode()):
            return 403, "missing or wrong token"
        if method == "POST" and headers.get("Content-Type", "").split(";")[0].strip().lower() != "application/json":
            return 415, "POST bodies must be application/json"
        return None

    def announce(self, what: str, stream=None) -> None:
        """The URL on the console (``stream``, stderr unless given; never through logging, whose handlers may write
        a file, nor into an output folder, which may be shared), and a line when the page is reachable from other
        machines."""
        stream = stream or sys.stderr
        stream.write(f"{what}: {self.url()}\n")
        stream.flush()
        if self.host not in LOOPBACK:
            logger.warning("host=%s: the page is reachable from the network, by anyone who has its URL", self.host)


def check_host(host: str, key: str) -> str:
    """A listening address option: a non-empty host name or IP address without a port or a scheme."""
    h = str(host).strip()
    if not h or any(c in h for c in "/ ?#@") or (h.count(":") == 1):
        raise ColonMapperError(f"{key}={host!r}: expected an address to listen on (127.0.0.1, the default)")
    return h
