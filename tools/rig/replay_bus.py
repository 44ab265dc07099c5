"""The one in-process fake bus: what EcuService asks of a python-can bus, without a bus.

Used where the ECU service replays frames on their own clock in one process (tools.analyze
on a log, tools.bench's tick costs, the tests): the caller queues the frames of a tick
(``append``/``extend``, or ``feed`` to replace the queue), ``recv`` hands them out in order and
``send`` keeps what the ECU sent in ``sent`` (``record=False``: only counted, for long replays).
"""
from __future__ import annotations

from collections import deque

__all__ = ["ReplayBus", "drive"]


class ReplayBus:
    """recv(timeout) pops the queued frames (None when empty); send(msg) is counted in
    ``sent_count`` and, with ``record`` (the default), kept in ``sent``."""

    channel_info = "replay"

    def __init__(self, messages=(), record: bool = True):
        self.queue = deque(messages)
        self.record = record
        self.sent: list = []
        self.sent_count = 0

    def append(self, msg) -> None:
        self.queue.append(msg)

    def extend(self, messages) -> None:
        self.queue.extend(messages)

    def feed(self, messages) -> None:
        """Replace the queue with ``messages`` (the frames of the next tick)."""
        self.queue = deque(messages)

    def __len__(self) -> int:
        return len(self.queue)

    def recv(self, timeout=None):
        return self.queue.popleft() if self.queue else None

    def send(self, msg, timeout=None) -> None:
        self.sent_count += 1
        if self.record:
            self.sent.append(msg)

    def shutdown(self) -> None:
        pass


def drive(service, bus: ReplayBus, frames, tick_s: float = 0.02, tail_ticks: int = 10) -> float:
    """Hand `frames` to `bus` on their own clock, ticking `service` (an ecu.service.EcuService on
    that bus) every `tick_s` s of it from the first frame on, then `tail_ticks` ticks more; the
    clock after the last tick (s)."""
    t = None
    for msg in frames:
        t = msg.timestamp + tick_s if t is None else t
        while msg.timestamp > t:
            service.tick(t)
            t += tick_s
        bus.append(msg)
    t = 0.0 if t is None else t
    for _ in range(tail_ticks):
        service.tick(t)
        t += tick_s
    return t

