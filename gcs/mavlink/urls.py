"""Link URLs in the forms pymavlink and MAVProxy users type.

======================================  ==================================================
form                                    meaning
======================================  ==================================================
``udpin:HOST:PORT``                     listen on HOST:PORT; reply to whoever sent
``udp:HOST:PORT``, ``HOST:PORT``        same as ``udpin`` (mavutil's default direction)
``udpout:HOST:PORT``                    send to HOST:PORT (and hear its replies)
``tcp:HOST:PORT``                       connect to a TCP server, reconnect when dropped
``tcpin:HOST:PORT``                     accept TCP connections (several clients at once)
``/dev/ttyUSB0``, ``/dev/ttyUSB0,57600`` serial device, optional baud rate
``serial:/dev/ttyACM0:115200``           same, explicit scheme (``,BAUD`` also accepted)
======================================  ==================================================

HOST may be a name, an IPv4 address or a bracketed IPv6 address (``[::1]``). Listening
forms accept port 0 (the OS picks a free port). The default baud rate is 115200, as in
``mavutil.mavlink_connection``. Parsing is pure: nothing is resolved or opened here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeAlias

from gcs.mavlink.errors import LinkUrlError

__all__ = [
    "DEFAULT_BAUD",
    "SERIAL_BAUD_RATES",
    "LinkUrl",
    "SerialUrl",
    "TcpInUrl",
    "TcpUrl",
    "UdpInUrl",
    "UdpOutUrl",
    "parse_link_url",
]

DEFAULT_BAUD = 115200
SERIAL_BAUD_RATES = frozenset(
    {
        1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000,
        576000, 921600, 1000000, 1152000, 1500000, 2000000, 2500000, 3000000, 3500000,
        4000000,
    }
)  # fmt: skip
"""Rates with a termios ``B<rate>`` constant on Linux."""


def _format_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


@dataclass(frozen=True, slots=True)
class UdpInUrl:
    """Listen for datagrams on ``host:port``; replies go to the peers heard from."""

    host: str
    port: int

    def __str__(self) -> str:
        return f"udpin:{_format_host(self.host)}:{self.port}"


@dataclass(frozen=True, slots=True)
class UdpOutUrl:
    """Send datagrams to ``host:port`` from an ephemeral local port."""

    host: str
    port: int

    def __str__(self) -> str:
        return f"udpout:{_format_host(self.host)}:{self.port}"


@dataclass(frozen=True, slots=True)
class TcpUrl:
    """Connect to the TCP server at ``host:port``."""

    host: str
    port: int

    def __str__(self) -> str:
        return f"tcp:{_format_host(self.host)}:{self.port}"


@dataclass(frozen=True, slots=True)
class TcpInUrl:
    """Accept TCP connections on ``host:port``."""

    host: str
    port: int

    def __str__(self) -> str:
        return f"tcpin:{_format_host(self.host)}:{self.port}"


@dataclass(frozen=True, slots=True)
class SerialUrl:
    """A serial device at ``baud`` (8N1, no flow control)."""

    device: str
    baud: int = DEFAULT_BAUD

    def __str__(self) -> str:
        return f"serial:{self.device}:{self.baud}"


LinkUrl: TypeAlias = UdpInUrl | UdpOutUrl | TcpUrl | TcpInUrl | SerialUrl

_NETWORK_SCHEMES: dict[str, type[UdpInUrl | UdpOutUrl | TcpUrl | TcpInUrl]] = {
    "udpin": UdpInUrl,
    "udp": UdpInUrl,
    "udpout": UdpOutUrl,
    "tcp": TcpUrl,
    "tcpin": TcpInUrl,
}
_LISTENING = (UdpInUrl, TcpInUrl)


def parse_link_url(url: str) -> LinkUrl:
    """Parse a link URL (see the module docstring for the forms).

    Raises:
        LinkUrlError: unknown scheme, missing or malformed host, port or baud rate.
    """
    text = url.strip()
    if not text:
        raise LinkUrlError(url, "empty link URL")
    if any(c.isspace() for c in text):
        raise LinkUrlError(url, "whitespace inside the URL")
    if text.startswith("/"):
        return _parse_serial(url, text, separators=",")
    scheme, sep, rest = text.partition(":")
    if not sep:
        raise LinkUrlError(url, "expected SCHEME:HOST:PORT or a /dev/... serial device")
    scheme = scheme.lower()
    if scheme == "serial":
        if not rest:
            raise LinkUrlError(url, "serial: needs a device path")
        return _parse_serial(url, rest, separators=",:")
    cls = _NETWORK_SCHEMES.get(scheme)
    if cls is None:
        if _looks_like_host_port(text):
            cls, rest = UdpInUrl, text  # bare HOST:PORT, as mavutil reads it
        else:
            known = ", ".join([*sorted(_NETWORK_SCHEMES), "serial"])
            raise LinkUrlError(url, f"unknown scheme {scheme!r} (known: {known})")
    host, port = _parse_host_port(url, rest, allow_zero=cls in _LISTENING)
    return cls(host, port)


def _looks_like_host_port(text: str) -> bool:
    host, sep, port = text.rpartition(":")
    bracketed = host.startswith("[") and host.endswith("]")
    return bool(sep and host and port.isdigit() and (bracketed or ":" not in host))


def _parse_host_port(url: str, rest: str, *, allow_zero: bool) -> tuple[str, int]:
    if rest.startswith("["):
        close = rest.find("]")
        if close < 0:
            raise LinkUrlError(url, "unclosed '[' in IPv6 host")
        host = rest[1:close]
        after = rest[close + 1 :]
        if not after.startswith(":"):
            raise LinkUrlError(url, "expected :PORT after the bracketed host")
        port_text = after[1:]
    else:
        host, sep, port_text = rest.rpartition(":")
        if not sep:
            raise LinkUrlError(url, "expected HOST:PORT")
        if ":" in host:
            raise LinkUrlError(url, "an IPv6 host must be bracketed, e.g. [::1]:14550")
    if not host:
        raise LinkUrlError(url, "missing host")
    return host, _parse_port(url, port_text, allow_zero=allow_zero)


def _parse_port(url: str, text: str, *, allow_zero: bool) -> int:
    if not text:
        raise LinkUrlError(url, "missing port")
    if not (text.isascii() and text.isdigit()):
        raise LinkUrlError(url, f"port {text!r} is not a number")
    port = int(text)
    low = 0 if allow_zero else 1
    if not low <= port <= 65535:
        raise LinkUrlError(url, f"port {port} is outside {low}-65535")
    return port


def _parse_serial(url: str, rest: str, *, separators: str) -> SerialUrl:
    device, baud_text = rest, ""
    # The baud rate follows the last separator, if what follows is a number: device paths
    # such as /dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0 contain colons.
    for sep in separators:
        head, found, tail = rest.rpartition(sep)
        if not found:
            continue
        if tail.isascii() and tail.isdigit():
            device, baud_text = head, tail
            break
        if not tail:
            raise LinkUrlError(url, f"missing baud rate after {sep!r}")
        if sep == ",":
            raise LinkUrlError(url, f"baud rate {tail!r} is not a number")
    if not device:
        raise LinkUrlError(url, "missing serial device path")
    if not baud_text:
        return SerialUrl(device)
    baud = int(baud_text)
    if baud not in SERIAL_BAUD_RATES:
        raise LinkUrlError(url, f"unsupported baud rate {baud}")
    return SerialUrl(device, baud)
