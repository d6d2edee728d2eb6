"""MAVLink URLs: both spellings, the aliases, the checks, and the two forms they print as."""

import pytest

from companion.link.url import MavlinkUrl


@pytest.mark.parametrize(("text", "kind", "host", "port"), [
    ("udpin:0.0.0.0:14550", "udpin", "0.0.0.0", 14550),
    ("udpin://0.0.0.0:14550", "udpin", "0.0.0.0", 14550),
    ("udpout:127.0.0.1:14540", "udpout", "127.0.0.1", 14540),
    ("udpout://192.168.1.5:14540", "udpout", "192.168.1.5", 14540),
    ("tcpin:0.0.0.0:5760", "tcpin", "0.0.0.0", 5760),
    ("tcpout://localhost:5760", "tcpout", "localhost", 5760),
    ("serial:///dev/ttyACM0:57600", "serial", "/dev/ttyACM0", 57600),
    ("serial:/dev/ttyUSB0:921600", "serial", "/dev/ttyUSB0", 921600),
    ("UDPIN:0.0.0.0:14550", "udpin", "0.0.0.0", 14550),
])
def test_both_spellings_parse_to_the_same_fields(text, kind, host, port):
    assert MavlinkUrl.parse(text) == MavlinkUrl(kind, host, port)


def test_pymavlink_aliases_udp_listens_and_tcp_connects():
    assert MavlinkUrl.parse("udp:0.0.0.0:14550") == MavlinkUrl("udpin", "0.0.0.0", 14550)
    assert MavlinkUrl.parse("tcp://127.0.0.1:5760") == MavlinkUrl("tcpout", "127.0.0.1", 5760)


def test_a_caller_can_give_udp_its_own_meaning():
    url = MavlinkUrl.parse("udp:127.0.0.1:14550", allowed=("udpout",), aliases={"udp": "udpout"})
    assert url == MavlinkUrl("udpout", "127.0.0.1", 14550)
    with pytest.raises(ValueError, match=r"'udp' \(udpin\) is not accepted here; use udpout:HOST:PORT"):
        MavlinkUrl.parse("udp:127.0.0.1:14550", allowed=("udpout",))


def test_listening_kinds_take_port_0_and_an_empty_host_as_every_interface():
    assert MavlinkUrl.parse("udpin://:14540") == MavlinkUrl("udpin", "0.0.0.0", 14540)
    assert MavlinkUrl.parse("tcpin:127.0.0.1:0") == MavlinkUrl("tcpin", "127.0.0.1", 0)


@pytest.mark.parametrize(("text", "why"), [
    ("udpout:127.0.0.1:0", "port 0 is outside 1..65535"),
    ("tcpout:127.0.0.1:65536", "port 65536 is outside 1..65535"),
    ("udpin:0.0.0.0:70000", "port 70000 is outside 0..65535"),
    ("udpout::14540", "udpout needs a host to send to"),
    ("udpin:0.0.0.0", "no port at the end"),
    ("udpin:0.0.0.0:", "no port at the end"),
    ("udpin:0.0.0.0:abc", "port 'abc' is not a number"),
    ("udpin:0.0.0.0:-1", "port '-1' is not a number"),
    ("udpin:0.0.0.0:\u0661\u0662", "is not a number"),  # Arabic-Indic digits: str.isdigit alone says yes
    ("serial:///dev/ttyACM0", "no baud rate at the end"),
    ("serial://:57600", "no device"),
    ("serial:///dev/ttyACM0:0", "baud rate 0"),
    ("http://127.0.0.1:80", "unknown kind 'http'"),
    ("127.0.0.1", "no kind"),
    ("", "no kind"),
])
def test_bad_urls_name_the_url_the_reason_and_the_accepted_forms(text, why):
    with pytest.raises(ValueError) as err:
        MavlinkUrl.parse(text)
    message = str(err.value)
    assert message.startswith(f"bad MAVLink URL {text!r}: ") and why in message
    assert "udpin:HOST:PORT" in message and "serial:DEVICE:BAUD" in message


def test_allowed_limits_the_kinds_and_the_forms_listed():
    with pytest.raises(ValueError) as err:
        MavlinkUrl.parse("serial:///dev/ttyACM0:57600", allowed=("udpin", "udpout"))
    assert str(err.value) == ("bad MAVLink URL 'serial:///dev/ttyACM0:57600': serial is not accepted here; "
                              "use udpin:HOST:PORT or udpout:HOST:PORT (or the same with '://')")


@pytest.mark.parametrize(("url", "pymavlink", "mavsdk"), [
    (MavlinkUrl("udpin", "0.0.0.0", 14550), "udpin:0.0.0.0:14550", "udpin://0.0.0.0:14550"),
    (MavlinkUrl("udpout", "127.0.0.1", 14540), "udpout:127.0.0.1:14540", "udpout://127.0.0.1:14540"),
    (MavlinkUrl("tcpin", "0.0.0.0", 5760), "tcpin:0.0.0.0:5760", "tcpin://0.0.0.0:5760"),
    (MavlinkUrl("tcpout", "127.0.0.1", 5760), "tcp:127.0.0.1:5760", "tcpout://127.0.0.1:5760"),
    (MavlinkUrl("serial", "/dev/ttyACM0", 57600), "serial:/dev/ttyACM0:57600", "serial:///dev/ttyACM0:57600"),
])
def test_prints_as_pymavlink_and_as_mavsdk_and_both_parse_back(url, pymavlink, mavsdk):
    assert str(url) == pymavlink and url.mavsdk == mavsdk
    assert MavlinkUrl.parse(str(url)) == url == MavlinkUrl.parse(url.mavsdk)


def test_frozen_and_hashable():
    url = MavlinkUrl.parse("udpin:0.0.0.0:14550")
    with pytest.raises(AttributeError):
        url.port = 1  # type: ignore[misc]
    assert {url: 1}[MavlinkUrl("udpin", "0.0.0.0", 14550)] == 1
