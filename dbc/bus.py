"""Opening the CAN bus the python-can way, for plant, ECU and tools alike.

Options are python-can's own (`can.cli.add_bus_arguments`: -i/--interface, -c/--channel,
-b/--bitrate, --fd, --bus-kwargs …) and its configuration (can.rc / ~/.canrc, CAN_INTERFACE,
CAN_CHANNEL, CAN_BITRATE …).  When neither names an interface, the default bus is
`udp_multicast` on python-can's default IPv6 group: the plant and the ECU as two processes on
one machine (or one link) with no CAN hardware.
"""
from __future__ import annotations

import argparse
import socket

DEFAULT_INTERFACE = "udp_multicast"
UDP_RECEIVE_BUFFER_BYTES = 4 << 20   # python-can's default socket holds only ~256 frames


class BusError(RuntimeError):
    """The bus could not be opened (message says which and why)."""


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    import can.cli

    can.cli.add_bus_arguments(parser)


def _configured_interface(namespace: argparse.Namespace) -> str | None:
    if getattr(namespace, "interface", None):
        return namespace.interface
    import can.util

    try:
        return can.util.load_config().get("interface")
    except Exception:       # a broken can.rc: let can.Bus report it
        return None


def open_bus(namespace: argparse.Namespace, **kwargs):
    """can.Bus from parsed python-can options, defaulting to udp_multicast."""
    import can
    import can.cli

    if _configured_interface(namespace) is None:
        namespace = argparse.Namespace(**vars(namespace))
        namespace.interface = DEFAULT_INTERFACE
    try:
        bus = can.cli.create_bus_from_namespace(namespace, **kwargs)
    except argparse.ArgumentError as exc:
        cause = exc.__cause__ or exc
        raise BusError(f"cannot open the CAN bus: {cause}") from None
    except Exception as exc:
        raise BusError(f"cannot open the CAN bus: {exc}") from None
    _enlarge_udp_buffer(bus)
    only_configured_group(bus)
    return bus


def only_configured_group(bus) -> None:
    """udp_multicast: hear only the configured group, not every group joined on the host.

    python-can binds the socket to the wildcard address, and Linux delivers to it the datagrams
    of every multicast group that any socket on the host has joined unless IPV6_MULTICAST_ALL
    (IP_MULTICAST_ALL for IPv4) is cleared: an ECU would otherwise act on a plant's frames sent
    to another group, and concurrent test runs would hear each other.
    """
    import sys

    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None or not sys.platform.startswith("linux"):
        return
    level, option = ((socket.IPPROTO_IPV6, getattr(socket, "IPV6_MULTICAST_ALL", 29))
                     if sock.family == socket.AF_INET6 else (socket.IPPROTO_IP, getattr(socket, "IP_MULTICAST_ALL", 49)))
    try:
        sock.setsockopt(level, option, 0)
    except OSError:
        pass


def _enlarge_udp_buffer(bus) -> None:
    """Give udp_multicast a 4 MiB receive buffer (no loss up to ~48 k frames/s measured here)."""
    multicast = getattr(bus, "_multicast", None)
    sock = getattr(multicast, "_socket", None)
    if sock is None:
        return
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RECEIVE_BUFFER_BYTES)
    except OSError:
        pass


def bus_description(bus, args=None) -> dict:
    """{"interface", "channel"} the bus was opened with, as python-can resolved them from the
    options and its configuration (can.rc, CAN_INTERFACE …); udp_multicast's default group when
    none was named (its channel_info says "unknown").  Without args: the bus class's own words."""
    if args is None:
        return {"interface": type(bus).__name__, "channel": getattr(bus, "channel_info", None)}
    import can.util

    given = {k: v for k in ("interface", "channel") if (v := getattr(args, k, None))}
    try:
        cfg = can.util.load_config(config=given)
    except Exception:           # a broken can.rc: open_bus has reported it already
        cfg = given
    interface = cfg.get("interface") or DEFAULT_INTERFACE
    channel = cfg.get("channel")
    if channel is None and interface == "udp_multicast":
        channel = getattr(type(bus), "DEFAULT_GROUP_IPv6", None)
    return {"interface": interface, "channel": None if channel is None else str(channel)}
