"""Per-input-ID watch for a second sender and for floods (issue 17, point 1: detect, don't follow).

E2E (CRC with the Data ID, alive counter) stops corruption and replay; it does not stop a node
that computes valid CRCs.  Such a node still leaves two traces that one honest sender never
does, and these are what ecu.frames.InputDecoder watches per input ID:

* **Two streams on one ID** (`ConflictMonitor`): an honest sender's counter only ever advances
  (frames lost on the bus skip it, a bus-level duplicate repeats the identical frame).  Two
  senders interleave: the frames of the one not followed arrive as "repeated" with other data
  or out of sequence, in alternation with the followed ones (a masquerader sending counter c+1
  right after each real c: every second frame; a second plant: every second frame too, on
  whatever counter offset).  CONFLICT_RAISE such frames among the last CONFLICT_FRAMES valid-CRC
  frames of the ID raise InputConflict, CONFLICT_CLEAR or fewer clear it.  Tuned against the
  project's fault injection: 5 % duplicates (identical: not counted) and two bursts of 3 stale
  counters per input (3 in a window) never raise it.
* **A flood** (`RateMonitor`): more than FLOOD_FACTOR × the input's cycle rate in a
  FLOOD_WINDOW_S window (the measured cycle, or MIN_CYCLE_S before it is measured), plus
  FLOOD_BURST frames, raises
  InputFlood for FLOOD_HOLD_S after the last window over the limit.  While it lasts, a frame of
  that ID is shed on its timestamp alone, before the CRC and the decoding, unless it falls
  within ±PHASE_WINDOW cycles of the followed sender's next slot (its grid as measured before
  the flood).  Of a slot's frames with a valid CRC one goes in: one whose signal bytes no other
  frame of the slot has (a flood repeats its content; the counter is no help, the flood's are
  in sequence too), else one with the content the sender's last frame had (at rest the flood
  and the sender say the same), else none (a lost frame).  A frame off the grid whose signal
  bytes are not the flood's finds the grid again.  So the real sender's frames still go in
  under a flood of constant content; a flood that imitates the sender's values cannot be told
  apart by E2E alone: a start during a flood is reported, never learned.
"""
from __future__ import annotations

from collections import deque

CONFLICT_FRAMES = 32
CONFLICT_RAISE = 8
CONFLICT_CLEAR = 1
FLOOD_WINDOW_S = 0.1
FLOOD_FACTOR = 3.0           # issue 17: "more than 3× its cycle"
# frames a window may hold beyond that: a burst is not a flood (tools.inject's bursts of bad frames,
# 4 of each of its 9 kinds at once, are 36 frames of one input ID)
FLOOD_BURST = 40
FLOOD_HOLD_S = 1.0
MIN_CYCLE_S = 0.001          # the fastest input cycle the plant offers (--cycle-ms 1)
# a flood's slot: the followed sender's frames arrive within this share of a cycle of their slot
# (udp_multicast on a loaded 2-core machine: jitter p99 0.8 ms at 10 ms; under a 10k/s flood the
# plant's frames came up to 3.3 ms late)
PHASE_WINDOW = 0.4
PHASE_GAIN = 0.1             # the slot grid follows the taken frames this slowly (a fake taken moves it little)


class ConflictMonitor:
    """Sliding count of frames that only a second sender explains (see the module doc)."""

    __slots__ = ("flags", "n", "active", "raised")

    def __init__(self):
        self.flags = deque(maxlen=CONFLICT_FRAMES)
        self.n = 0
        self.active = False
        self.raised = 0           # times raised

    def note(self, anomaly: bool) -> None:
        if not (anomaly or self.n or self.active):
            self.flags.append(False)            # (a clean frame in a clean window: nothing else changes)
            return
        if len(self.flags) == CONFLICT_FRAMES:
            self.n -= self.flags[0]
        self.flags.append(anomaly)
        self.n += anomaly
        if not self.active and self.n >= CONFLICT_RAISE:
            self.active, self.raised = True, self.raised + 1
        elif self.active and self.n <= CONFLICT_CLEAR:
            self.active = False


class RateMonitor:
    """Frames of one ID per FLOOD_WINDOW_S against a limit; `flooded` while over it (+ hold)."""

    __slots__ = ("t0", "count", "until", "last_t", "raised", "slot", "grid_t", "dominant")

    def __init__(self):
        self.t0 = None
        self.count = 0
        self.until = float("-inf")
        self.last_t = float("-inf")
        self.raised = 0
        self.slot = None          # the flood's current slot: [n, score, t, counter, values, now, candidates]
        self.grid_t = None        # the slot grid's anchor (a time on the followed sender's grid)
        self.dominant = None      # the signal bytes the flood's frames repeat (a slot's most common)

    def over(self, t: float, limit: float) -> bool:
        """Count a frame at `t` (s); True while the ID is flooded."""
        if self.t0 is None or not 0.0 <= t - self.t0 < FLOOD_WINDOW_S:
            self.t0, self.count = t, 0
        self.count += 1
        self.last_t = t
        if self.count > limit:
            if t >= self.until:
                self.raised += 1
            self.until = t + FLOOD_HOLD_S
        return t < self.until

    @property
    def flooded(self) -> bool:
        return self.last_t < self.until
