"""python -m tools.inject — a fault-injecting man-in-the-middle relay between two CAN buses.

    python -m tools.inject --in-interface udp_multicast --in-channel GROUP_A \\
                           --out-interface udp_multicast --out-channel GROUP_B \\
                           [--seed N] [--drop P] [--jitter-ms J] [--delay-ms D] [--duplicate P]
                           [--reorder P] [--bad-at S ...] [--bad-count N] [--bad-kinds K,K]
                           [--flood-at S] [--flood-seconds S] [--flood-rate FPS]
                           [--error-frames N] [--remote-frames N] [--duration S]

Listens on the IN bus (where the plant sends), forwards every frame to the OUT bus (where the
ECU listens) and applies faults to the *subject* frames (default: the DBC's E2E-protected
inputs, EngineData and IsgData; `--ids` to choose):

* random loss (`--drop P`), a fixed delay (`--delay-ms`) plus uniform arrival jitter of ±J ms
  (`--jitter-ms J`; the delay is at least J so that no frame is sent before it was received),
  duplicates (`--duplicate P`: the copy follows the original), reordering (`--reorder P`: the
  frame is held back and sent right after the next subject frame of another ID).  Frames of
  one ID keep their order, as on a CAN bus (arbitration reorders IDs, never one ID's frames);
* bursts of bad frames at given times (`--bad-at S [S …]`, seconds after the first relayed
  frame; `--bad-count` frames of each kind per input message), every one of them detectably
  bad: `crc` (CRC byte wrong), `counter_repeated` (copy of the last frame), `counter_stale`
  (an old alive counter, valid CRC), `counter_invalid` (counter 15), `dlc` (7 bytes), `range`
  (next counter, valid CRC, a value outside the DBC's [min, max] or NaN — only where the DBC
  leaves room for one: its signals must not span their whole raw range), `extended_id` (a
  valid frame with the input ID as a 29-bit ID), `remote_frame`, `garbage` (random payload,
  CRC forced wrong); plus `--error-frames N` error frames and `--remote-frames N` per burst;
* a flood of unknown standard IDs at `--flood-rate` frames/s (default 8750: a saturated
  1 Mbit/s classical CAN bus) for `--flood-seconds`, starting `--flood-at` s after the first
  relayed frame.

One random generator seeded by `--seed` decides the per-frame faults (four draws per subject
frame, whatever is enabled), so the same seed and traffic give the same faults; a second one,
seeded from it, makes the bad-frame and flood contents.  JSON lines on stdout: `ready`,
`stats` (every `--stats-every` s) and `stopped`, each with the faults injected by kind and
`expected_rejections` — what an E2E receiver must count, by the reasons of ecu.frames.
SIGINT/SIGTERM or `--duration` stop it.  Bad arguments or a bus that cannot be opened: one
`error:` line on stderr, exit 2.
"""
from __future__ import annotations

import argparse
import heapq
import json
import math
import random
import signal
import sys
import threading
import time
from collections import Counter

import can

import dbc
from dbc import e2e
from dbc.errors import UsageError

BAD_KINDS = ("crc", "counter_repeated", "counter_stale", "counter_invalid", "dlc", "range",
             "extended_id", "remote_frame", "garbage")
# the ecu.frames rejection reason each injected kind must produce
REASON = {"crc": "crc", "garbage": "crc", "counter_repeated": "counter_repeated",
          "counter_stale": "counter_sequence", "counter_invalid": "counter_invalid",
          "dlc": "dlc", "range": "range", "extended_id": "unknown_id",
          "remote_frame": "remote_frame", "error_frame": "error_frame",
          "unknown_id": "unknown_id", "duplicate": "counter_repeated"}
CLASSIC_CAN_FRAMES_PER_S = 8750     # 1 Mbit/s, 8-byte frames with stuffing ≈ 114 bit each


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text}: must be a probability in [0, 1]")
    return value


def _non_negative(text: str) -> float:
    value = float(text)
    if not value >= 0.0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text}: must be a finite number ≥ 0")
    return value


def _ids(text: str) -> list[int]:
    try:
        return [int(part, 0) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text}: expected IDs like 0x100,0x101") from None


def _kinds(text: str) -> list[str]:
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    bad = sorted(set(kinds) - set(BAD_KINDS))
    if bad:
        raise argparse.ArgumentTypeError(f"unknown kind(s) {', '.join(bad)}; choose from {', '.join(BAD_KINDS)}")
    return kinds


def build_parser() -> argparse.ArgumentParser:
    import can.cli

    p = _Parser(prog="python -m tools.inject", description=__doc__.split("\n\n")[2].replace("\n", " "),
                formatter_class=argparse.RawDescriptionHelpFormatter)
    can.cli.add_bus_arguments(p, prefix="in", group_title="input bus (where the plant sends)")
    can.cli.add_bus_arguments(p, prefix="out", group_title="output bus (where the ECU listens)")
    p.add_argument("-i", dest="in_interface", default=argparse.SUPPRESS, choices=sorted(can.VALID_INTERFACES),
                   help="same as --in-interface")
    p.add_argument("-c", dest="in_channel", default=argparse.SUPPRESS, help="same as --in-channel")
    p.add_argument("--dbc", metavar="PATH", help="CAN database (default: the bundled contract)")
    p.add_argument("--ids", type=_ids, metavar="ID,ID", help="subject frame IDs (default: the E2E inputs)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default %(default)s)")
    p.add_argument("--drop", type=_probability, default=0.0, metavar="P", help="loss probability")
    p.add_argument("--jitter-ms", type=_non_negative, default=0.0, metavar="J", help="uniform ±J ms arrival jitter")
    p.add_argument("--delay-ms", type=_non_negative, default=0.0, metavar="D", help="fixed delay (ms, at least J)")
    p.add_argument("--duplicate", type=_probability, default=0.0, metavar="P", help="duplicate probability")
    p.add_argument("--reorder", type=_probability, default=0.0, metavar="P",
                   help="probability that a frame is swapped with the next subject frame")
    p.add_argument("--bad-at", type=_non_negative, nargs="+", default=[], metavar="S",
                   help="times of bad-frame bursts (s after the first relayed frame)")
    p.add_argument("--bad-count", type=int, default=5, metavar="N", help="frames per kind and input per burst")
    p.add_argument("--bad-kinds", type=_kinds, default=list(BAD_KINDS), metavar="K,K",
                   help="kinds in a burst (default all: %s)" % ",".join(BAD_KINDS))
    p.add_argument("--error-frames", type=int, default=0, metavar="N", help="error frames per burst")
    p.add_argument("--remote-frames", type=int, default=0, metavar="N",
                   help="extra remote frames on the input IDs per burst")
    p.add_argument("--flood-at", type=_non_negative, default=None, metavar="S",
                   help="start of an unknown-ID flood (s after the first relayed frame)")
    p.add_argument("--flood-seconds", type=_non_negative, default=1.0, metavar="S")
    p.add_argument("--flood-rate", type=_non_negative, default=float(CLASSIC_CAN_FRAMES_PER_S), metavar="FPS",
                   help="flood frames per second (default %(default)g: a saturated 1 Mbit/s bus)")
    p.add_argument("--duration", type=_non_negative, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--stats-every", type=_non_negative, default=1.0, metavar="S",
                   help="stats line period (s; 0: only at the end)")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def only_own_group(bus) -> bool:
    """udp_multicast: receive only the group this bus joined (True if the option was set).

    python-can binds every udp_multicast socket to the wildcard address and one port, and Linux
    then delivers to it the datagrams of *every* group that any socket on the host (network
    namespace) has joined (IPV6_MULTICAST_ALL / IP_MULTICAST_ALL default to 1): a relay between
    two groups would hear both and feed itself.  Clearing the option restores one bus per group.
    """
    import socket

    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None or not sys.platform.startswith("linux"):
        return False
    level, option = ((socket.IPPROTO_IPV6, getattr(socket, "IPV6_MULTICAST_ALL", 29))
                     if sock.family == socket.AF_INET6 else (socket.IPPROTO_IP, getattr(socket, "IP_MULTICAST_ALL", 49)))
    try:
        sock.setsockopt(level, option, 0)
    except OSError:
        return False
    return True


def _bus_namespace(args, prefix: str) -> argparse.Namespace:
    keys = ("channel", "interface", "bitrate", "fd", "data_bitrate", "can_filters", "timing", "bus_kwargs")
    return argparse.Namespace(**{k: getattr(args, f"{prefix}_{k}") for k in keys if hasattr(args, f"{prefix}_{k}")})


class Faults:
    """Per-frame fault decisions (seeded) and the bad-frame factory."""

    def __init__(self, args, db):
        self.args = args
        self.db = db
        self.rng = random.Random(args.seed)
        self.content = random.Random(args.seed * 7919 + 1)
        inputs = [db.get_message_by_name(n) for n in dbc.E2E_MESSAGES]
        self.inputs = {m.frame_id: m for m in inputs}
        self.subject = set(args.ids) if args.ids else set(self.inputs)
        self.known_ids = {m.frame_id for m in db.messages}
        self.unknown_pool = [i for i in range(0x800) if i not in self.known_ids]
        self.jitter_s = args.jitter_ms / 1000.0
        self.base_s = max(args.delay_ms / 1000.0, self.jitter_s)
        self.counts: Counter = Counter()
        self.unavailable: Counter = Counter()
        self.range_plan = {fid: self._range_signal(m) for fid, m in self.inputs.items()}

    def decide(self):
        """(drop, duplicate, reorder, delay_s) for one subject frame: always four draws."""
        a = self.args
        u_drop, u_dup, u_reo, u_jit = (self.rng.random() for _ in range(4))
        delay = self.base_s + (2.0 * u_jit - 1.0) * self.jitter_s
        return u_drop < a.drop, u_dup < a.duplicate, u_reo < a.reorder, delay

    # ---- bad frames -----------------------------------------------------------------------
    @staticmethod
    def _range_signal(msg):
        """(signal, out-of-range physical value) for a value the DBC's limits exclude, or None."""
        for s in msg.signals:
            if s.name in (dbc.CRC, dbc.ALIVE_COUNTER):
                continue
            if s.is_float:
                return s, math.nan
            if s.minimum is None and s.maximum is None:
                continue
            raw_lo, raw_hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
            phys = sorted((s.offset + s.scale * raw_lo, s.offset + s.scale * raw_hi))
            if s.maximum is not None and phys[1] > s.maximum + abs(s.scale) / 2:
                return s, phys[1]
            if s.minimum is not None and phys[0] < s.minimum - abs(s.scale) / 2:
                return s, phys[0]
        return None

    @staticmethod
    def _with_counter(fid: int, data: bytes, counter: int) -> bytes:
        out = bytearray(data)
        out[1] = (out[1] & 0xF0) | (counter & 0x0F)
        return e2e.protect(fid, out)

    def bad_frames(self, last: dict[int, bytes]) -> list[can.Message]:
        """One burst: `bad_count` frames of each kind per input ID (from its last sent frame)."""
        a, rnd, out = self.args, self.content, []
        for fid, msg in self.inputs.items():
            data = last.get(fid)
            if data is None or len(data) != 8:
                self.unavailable["no_frame_seen_yet"] += 1
                continue
            counter = data[1] & 0x0F
            nxt = e2e.next_counter(counter)
            for kind in a.bad_kinds:
                for _ in range(a.bad_count):
                    frame = self._bad(kind, fid, msg, data, counter, nxt, rnd)
                    if frame is None:
                        self.unavailable[kind] += 1
                        continue
                    out.append(frame)
                    self.counts[kind] += 1
            for _ in range(a.remote_frames):
                out.append(can.Message(arbitration_id=fid, is_extended_id=False, is_remote_frame=True, dlc=8))
                self.counts["remote_frame"] += 1
        for _ in range(a.error_frames):
            out.append(can.Message(arbitration_id=0x4, is_extended_id=True, is_error_frame=True,
                                   dlc=8, data=bytes(8)))      # error class: controller problem
            self.counts["error_frame"] += 1
        rnd.shuffle(out)
        return out

    def _bad(self, kind, fid, msg, data, counter, nxt, rnd):
        std = dict(arbitration_id=fid, is_extended_id=False)
        if kind == "crc":
            frame = bytearray(self._with_counter(fid, data, nxt))
            frame[0] ^= rnd.randrange(1, 256)
            return can.Message(**std, data=bytes(frame))
        if kind == "garbage":
            frame = bytearray(rnd.randbytes(8))
            if e2e.check_crc(fid, frame):
                frame[0] ^= 0xFF
            return can.Message(**std, data=bytes(frame))
        if kind == "counter_repeated":
            return can.Message(**std, data=data)
        if kind == "counter_stale":
            return can.Message(**std, data=self._with_counter(fid, data, (counter - 5) % e2e.COUNTER_MODULO))
        if kind == "counter_invalid":
            return can.Message(**std, data=self._with_counter(fid, data, e2e.COUNTER_INVALID))
        if kind == "dlc":
            return can.Message(**std, data=self._with_counter(fid, data, nxt)[:7])
        if kind == "extended_id":
            return can.Message(arbitration_id=fid, is_extended_id=True, data=self._with_counter(fid, data, nxt))
        if kind == "remote_frame":
            return can.Message(**std, is_remote_frame=True, dlc=8)
        if kind == "range":
            plan = self.range_plan.get(fid)
            if plan is None:
                return None
            sig, value = plan
            values = msg.decode(data, decode_choices=False)
            values[sig.name] = value
            raw = msg.encode(values, scaling=True, strict=False)
            return can.Message(**std, data=self._with_counter(fid, bytes(raw), nxt))
        raise ValueError(kind)

    def flood_frame(self) -> can.Message:
        return can.Message(arbitration_id=self.content.choice(self.unknown_pool), is_extended_id=False,
                           data=self.content.randbytes(8))

    def expected_rejections(self, counts: dict | None = None) -> dict:
        out = Counter()
        for kind, n in (dict(self.counts) if counts is None else counts).items():
            if kind in REASON:
                out[REASON[kind]] += n
        return dict(out)


class Relay:
    """Receiver (caller's thread) → heap of (due time, frame) → sender thread."""

    def __init__(self, in_bus, out_bus, faults: Faults, args, emit):
        self.in_bus, self.out_bus, self.faults, self.args, self.emit = in_bus, out_bus, faults, args, emit
        self.heap: list = []
        self.cond = threading.Condition()
        self.seq = 0
        self.stop = threading.Event()
        self.t_first = None
        self.held = None               # (msg, held since, duplicate) for a reorder
        self.last_due: dict[int, float] = {}
        self.received = self.forwarded = self.send_errors = 0
        self.forwarded_by_id: Counter = Counter()
        self.last_sent: dict[int, bytes] = {}
        self.bursts_done = 0
        self.flood_sent = 0
        self.sender = threading.Thread(target=self._send_loop, name="inject-sender", daemon=True)

    def _push(self, due: float, msg: can.Message, genuine: bool) -> None:
        with self.cond:
            heapq.heappush(self.heap, (due, self.seq, msg, genuine))
            self.seq += 1
            self.cond.notify()

    def _schedule(self, due: float, msg: can.Message, copy: can.Message | None) -> float:
        """Push a subject frame (and its duplicate) keeping each ID's frames in order, as CAN
        does: arbitration reorders frames of different IDs, never those of one ID."""
        due = max(due, self.last_due.get(msg.arbitration_id, -math.inf) + 1e-6)
        self._push(due, msg, True)
        if copy is not None:
            due += 1e-6
            self._push(due, copy, False)
        self.last_due[msg.arbitration_id] = due
        return due

    def _release_held(self, after: float) -> None:
        msg, _, copy = self.held
        self.held = None
        self._schedule(after + 1e-5, msg, copy)

    def receive_loop(self) -> None:
        f, deadline = self.faults, None
        if self.args.duration is not None:
            deadline = time.monotonic() + self.args.duration
        while not self.stop.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            try:
                msg = self.in_bus.recv(timeout=0.02)
            except (can.CanError, OSError, ValueError):
                f.counts["malformed_in"] += 1
                continue
            now = time.monotonic()
            if self.held is not None and now - self.held[1] > 0.05:
                self._release_held(now)
            if msg is None:
                continue
            self.received += 1
            if self.t_first is None:
                self.t_first = now
            subject = (not msg.is_extended_id and not msg.is_error_frame and not msg.is_remote_frame
                       and msg.arbitration_id in f.subject)
            if not subject:
                self._push(now, msg, True)
                continue
            drop, dup, reorder, delay = f.decide()
            if drop:
                f.counts["drop"] += 1
                continue
            if delay > 0:
                f.counts["jitter" if f.jitter_s > 0 else "delay"] += 1
            due = now + delay
            copy = None
            if dup:      # the copy follows its original, wherever that goes
                f.counts["duplicate"] += 1
                copy = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=bytes(msg.data))
            if self.held is not None and self.held[0].arbitration_id == msg.arbitration_id:
                self._release_held(now)          # never swap two frames of one ID
            if reorder and self.held is None:
                self.held = (msg, now, copy)
                continue
            due = self._schedule(due, msg, copy)
            if self.held is not None:
                f.counts["reorder"] += 1         # the held frame goes after this one
                self._release_held(due)
        if self.held is not None:
            self._release_held(time.monotonic())
        self.stop.set()

    def _send(self, msg: can.Message, genuine: bool) -> None:
        try:
            self.out_bus.send(msg)
        except (can.CanError, OSError, ValueError):
            self.send_errors += 1
            return
        if genuine:
            self.forwarded += 1
            self.forwarded_by_id[msg.arbitration_id] += 1
            if not msg.is_extended_id and msg.arbitration_id in self.faults.inputs and len(msg.data) == 8:
                self.last_sent[msg.arbitration_id] = bytes(msg.data)

    def _send_loop(self) -> None:
        a, f = self.args, self.faults
        bursts = sorted(a.bad_at)
        flood_total = int(round(a.flood_rate * a.flood_seconds)) if a.flood_at is not None else 0
        next_stats = time.monotonic() + a.stats_every if a.stats_every > 0 else math.inf
        while True:
            now = time.monotonic()
            due_items = []
            with self.cond:
                while self.heap and self.heap[0][0] <= now:
                    due_items.append(heapq.heappop(self.heap))
                empty = not self.heap
                wait = (self.heap[0][0] - now) if self.heap else 0.01
            for _, _, msg, genuine in due_items:
                self._send(msg, genuine)
            if self.t_first is not None:
                elapsed = now - self.t_first
                while self.bursts_done < len(bursts) and elapsed >= bursts[self.bursts_done]:
                    for msg in f.bad_frames(self.last_sent):
                        self._send(msg, False)
                    self.bursts_done += 1
                if flood_total and elapsed >= a.flood_at:
                    want = min(flood_total, int((elapsed - a.flood_at) * a.flood_rate))
                    for _ in range(want - self.flood_sent):
                        self._send(f.flood_frame(), False)
                        f.counts["unknown_id"] += 1
                    self.flood_sent = max(self.flood_sent, want)
                    if self.flood_sent < flood_total:
                        wait = min(wait, 0.0005)
                if self.bursts_done < len(bursts):
                    wait = min(wait, max(0.0, bursts[self.bursts_done] - elapsed))
            if now >= next_stats:
                self.emit(self.stats("stats"))
                next_stats += a.stats_every
            if self.stop.is_set() and empty and self.held is None:
                return
            with self.cond:
                if not self.heap or self.heap[0][0] > time.monotonic():
                    self.cond.wait(timeout=max(0.0, min(wait, 0.01)))

    def stats(self, event: str) -> dict:
        f = self.faults
        counts = dict(f.counts)          # one copy: the receiver thread counts on meanwhile
        names = {m.frame_id: m.name for m in f.db.messages}
        return {"event": event, "received": self.received, "forwarded": self.forwarded,
                "forwarded_by_message": {names.get(i, f"0x{i:X}"): n for i, n in sorted(self.forwarded_by_id.items())},
                "faults": dict(sorted(counts.items())), "expected_rejections": f.expected_rejections(counts),
                "unavailable": dict(f.unavailable), "bursts": self.bursts_done, "send_errors": self.send_errors}


def run(args) -> int:
    from dbc.bus import bus_description, open_bus

    if args.bad_count < 0 or args.error_frames < 0 or args.remote_frames < 0:
        raise UsageError("--bad-count, --error-frames and --remote-frames must be ≥ 0")
    if getattr(args, "in_channel", None) is None or getattr(args, "out_channel", None) is None:
        raise UsageError("both --in-channel (or -c) and --out-channel are required")
    same_iface = getattr(args, "in_interface", None) == getattr(args, "out_interface", None)
    if same_iface and str(args.in_channel) == str(args.out_channel):
        raise UsageError("the input and output bus are the same: the relay would feed itself")
    db = dbc.load(args.dbc)
    dbc.require_messages(db, {n: dbc.CONTRACT[n] for n in dbc.E2E_MESSAGES})
    faults = Faults(args, db)
    emit = lambda event: print(json.dumps(event), flush=True)
    in_bus = open_bus(_bus_namespace(args, "in"))
    try:
        out_bus = open_bus(_bus_namespace(args, "out"))
    except BaseException:
        in_bus.shutdown()
        raise
    for bus in (in_bus, out_bus):
        only_own_group(bus)
    relay = Relay(in_bus, out_bus, faults, args, emit)

    def stop(signum, frame):
        relay.stop.set()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        emit({"event": "ready", "in": bus_description(in_bus), "out": bus_description(out_bus), "seed": args.seed,
              "subject_ids": sorted(faults.subject),
              "range_possible": {f"0x{k:X}": v is not None for k, v in faults.range_plan.items()}})
        relay.sender.start()
        relay.receive_loop()
        relay.sender.join(timeout=10)
    finally:
        in_bus.shutdown()
        out_bus.shutdown()
        emit(relay.stats("stopped"))
    return 0


def main(argv=None) -> int:
    debug = "--debug" in (sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)
        return run(args)
    except KeyboardInterrupt:
        return 0
    except (UsageError, dbc.DbcError, ValueError, RuntimeError, OSError, can.CanError) as exc:
        if debug:
            raise
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
