"""Starting the plant and the ECU as OS processes and following their JSON lines.

Used by tools.demo, tools.bench and the pytest harness (tests/conftest.py).  Each run gets
its own udp_multicast group, so concurrent runs never hear each other.
"""
from __future__ import annotations

import json
import os
import queue
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def unique_group() -> str:
    """A fresh IPv6 multicast group in python-can's default prefix (ff15:7079:7468:6f6e:…)."""
    r = random.SystemRandom()
    return "ff15:7079:7468:6f6e:6465:%04x:%04x:%04x" % (os.getpid() & 0xFFFF, r.getrandbits(16), r.getrandbits(16))


class Proc:
    """A child process whose stdout JSON lines are collected by a reader thread."""

    def __init__(self, name: str, args: list[str], env: dict | None = None, cwd: Path = ROOT):
        self.name = name
        self.args = [sys.executable, "-m", *args]
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        full_env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), full_env.get("PYTHONPATH", "")]))
        self.popen = subprocess.Popen(self.args, cwd=cwd, env=full_env, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True, bufsize=1)
        self.events: list[dict] = []
        self.lines: "queue.Queue[dict]" = queue.Queue()
        self.stdout_other: list[str] = []
        self.stderr_lines: list[str] = []
        self._threads = [threading.Thread(target=self._read_stdout, daemon=True),
                         threading.Thread(target=self._read_stderr, daemon=True)]
        for t in self._threads:
            t.start()

    def _read_stdout(self):
        for line in self.popen.stdout:
            line = line.strip()
            if not line:
                continue
            try:
                event = json.loads(line)
            except ValueError:
                self.stdout_other.append(line)
                continue
            self.events.append(event)
            self.lines.put(event)

    def _read_stderr(self):
        for line in self.popen.stderr:
            self.stderr_lines.append(line.rstrip("\n"))

    def wait_for(self, kind: str, timeout: float, predicate=None) -> dict:
        """Next event of this kind (events already seen count); raises TimeoutError/RuntimeError."""
        deadline = time.monotonic() + timeout
        for event in list(self.events):
            if event.get("event") == kind and (predicate is None or predicate(event)):
                return event
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"{self.name}: no {kind!r} event within {timeout:.0f} s; last events: "
                                   f"{self.events[-6:]}; stderr: {self.stderr()[-2000:]}")
            try:
                event = self.lines.get(timeout=min(left, 0.2))
            except queue.Empty:
                if self.popen.poll() is not None and self.lines.empty():
                    raise RuntimeError(f"{self.name} exited with {self.popen.returncode} before {kind!r}; "
                                       f"stderr: {self.stderr()[-2000:]}")
                continue
            if event.get("event") == kind and (predicate is None or predicate(event)):
                return event

    def of_kind(self, kind: str) -> list[dict]:
        return [e for e in self.events if e.get("event") == kind]

    def stderr(self) -> str:
        return "\n".join(self.stderr_lines)

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait, then SIGKILL; returns the exit code."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        for t in self._threads:
            t.join(timeout=2.0)
        return self.popen.returncode

    def wait(self, timeout: float) -> int:
        """Wait for the process to exit; a process still running after `timeout` s raises
        TimeoutError with its last events and stderr (what it was doing when it did not stop)."""
        try:
            self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise TimeoutError(f"{self.name}: still running {timeout:.0f} s later; last events: "
                               f"{self.events[-6:]}; stderr: {self.stderr()[-2000:]}") from None
        for t in self._threads:
            t.join(timeout=2.0)
        return self.popen.returncode


def bus_args(interface: str, channel: str) -> list[str]:
    return ["-i", interface, "-c", channel]


class BusCollector(threading.Thread):
    """Receives and decodes every frame on a bus: frames[name] = [(timestamp, signals)]."""

    def __init__(self, bus, db):
        super().__init__(daemon=True)
        self.bus, self.db = bus, db
        self.frames: dict[str, list] = {}
        self.raw: list = []
        self._halt = threading.Event()

    def run(self):
        while not self._halt.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is None:
                continue
            self.raw.append(msg)
            if msg.is_error_frame:
                continue
            try:
                m = self.db.get_message_by_frame_id(msg.arbitration_id)
                values = m.decode(msg.data, decode_choices=False)
            except Exception:
                continue
            self.frames.setdefault(m.name, []).append((msg.timestamp, values))

    def stop(self):
        self._halt.set()
        self.join(timeout=2)


def socket_ports(pid: int) -> dict[str, list]:
    """{'tcp_listen': [ports], 'udp': [ports], 'other_inet': n} of one process, from /proc."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = {"tcp_listen": [], "tcp": [], "udp": []}
    for kind in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/{pid}/net/{kind}").read_text().splitlines()[1:]:
            f = line.split()
            if f[9] in inodes:
                port = int(f[1].rsplit(":", 1)[1], 16)
                if kind.startswith("udp"):
                    out["udp"].append(port)
                else:
                    out["tcp_listen" if f[3] == "0A" else "tcp"].append(port)
    return out
