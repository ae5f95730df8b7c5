"""Link URL parsing: every accepted form, and the reason for each refusal."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from gcs.mavlink.errors import LinkUrlError, MavlinkError
from gcs.mavlink.urls import (
    SERIAL_BAUD_RATES,
    LinkUrl,
    SerialUrl,
    TcpInUrl,
    TcpUrl,
    UdpInUrl,
    UdpOutUrl,
    parse_link_url,
)


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("udpin:0.0.0.0:14550", UdpInUrl("0.0.0.0", 14550)),
        ("udp:127.0.0.1:14550", UdpInUrl("127.0.0.1", 14550)),  # mavutil: udp means listen
        ("127.0.0.1:14550", UdpInUrl("127.0.0.1", 14550)),  # bare HOST:PORT, as mavutil
        ("udpin:127.0.0.1:0", UdpInUrl("127.0.0.1", 0)),  # listening: OS picks the port
        ("udpout:10.0.0.5:14550", UdpOutUrl("10.0.0.5", 14550)),
        ("udpout:[::1]:14550", UdpOutUrl("::1", 14550)),
        ("[::1]:14551", UdpInUrl("::1", 14551)),
        ("tcp:localhost:5760", TcpUrl("localhost", 5760)),
        ("tcpin:0.0.0.0:5760", TcpInUrl("0.0.0.0", 5760)),
        ("TCP:sim.local:5760", TcpUrl("sim.local", 5760)),
        ("/dev/ttyUSB0", SerialUrl("/dev/ttyUSB0", 115200)),
        ("/dev/ttyUSB0,57600", SerialUrl("/dev/ttyUSB0", 57600)),
        ("serial:/dev/ttyACM0:115200", SerialUrl("/dev/ttyACM0", 115200)),
        ("serial:/dev/ttyACM0,921600", SerialUrl("/dev/ttyACM0", 921600)),
        ("serial:/dev/ttyACM0", SerialUrl("/dev/ttyACM0", 115200)),
        (
            "/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0,57600",
            SerialUrl("/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0", 57600),
        ),
        (
            "serial:/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0",
            SerialUrl("/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0", 115200),
        ),
        ("  udpin:0.0.0.0:14550\n", UdpInUrl("0.0.0.0", 14550)),
    ],
)
def test_accepted_forms(url: str, expected: LinkUrl) -> None:
    assert parse_link_url(url) == expected


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("", "empty"),
        ("ftp:host:21", "unknown scheme 'ftp'"),
        ("udpin", "expected SCHEME:HOST:PORT"),
        ("udpin:host", "expected HOST:PORT"),
        ("udpin::14550", "missing host"),
        ("udpin:host:", "missing port"),
        ("udpin:host:port", "port 'port' is not a number"),
        ("udpin:host:-1", "not a number"),
        ("udpin:host:65536", "outside 0-65535"),
        ("udpout:host:0", "outside 1-65535"),
        ("tcp:host:0", "outside 1-65535"),
        ("tcp:::1:5760", "must be bracketed"),
        ("tcp:[::1:5760", "unclosed"),
        ("tcp:[::1]5760", "expected :PORT"),
        ("udpin:0.0.0.0:14 550", "whitespace"),
        ("/dev/ttyUSB0,", "missing baud rate"),
        ("/dev/ttyUSB0,fast", "baud rate 'fast' is not a number"),
        ("/dev/ttyUSB0,12345", "unsupported baud rate 12345"),
        ("serial:", "needs a device path"),
        ("serial:/dev/ttyACM0:", "missing baud rate"),
        ("serial::57600", "missing serial device path"),
    ],
)
def test_refusals_name_the_url_and_the_reason(url: str, reason: str) -> None:
    with pytest.raises(LinkUrlError) as caught:
        parse_link_url(url)
    error = caught.value
    assert isinstance(error, ValueError) and isinstance(error, MavlinkError)
    assert error.url == url
    assert reason in error.reason
    assert repr(url) in str(error) and reason in str(error)


_hosts = st.one_of(
    st.from_regex(r"[a-z][a-z0-9.-]{0,20}", fullmatch=True),
    st.ip_addresses(v=4).map(str),
    st.ip_addresses(v=6).map(str),
)
_network_urls = st.one_of(
    st.builds(UdpInUrl, _hosts, st.integers(0, 65535)),
    st.builds(TcpInUrl, _hosts, st.integers(0, 65535)),
    st.builds(UdpOutUrl, _hosts, st.integers(1, 65535)),
    st.builds(TcpUrl, _hosts, st.integers(1, 65535)),
)
_serial_urls = st.builds(
    SerialUrl,
    st.from_regex(r"/dev/[A-Za-z0-9_/:.-]{1,30}", fullmatch=True),
    st.sampled_from(sorted(SERIAL_BAUD_RATES)),
)


@given(st.one_of(_network_urls, _serial_urls))
def test_str_is_a_url_that_parses_back(url: LinkUrl) -> None:
    assert parse_link_url(str(url)) == url
