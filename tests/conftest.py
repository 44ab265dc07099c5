"""Process-level test harness: plant and ECU as subprocesses on a private udp_multicast group.

`live` starts processes on a group of their own (tests never hear each other), gives the test
a python-can bus on the same group and the DBC, and at the end stops everything (SIGTERM, then
SIGKILL), fails the test if a process printed a traceback, and closes the bus.

udp_multicast sends IPv6 multicast; on the shared build machines that would leave the machine,
so these tests run only inside a private network namespace (`make test` wraps pytest in
../shared/tools/in-private-netns there) or when CAN_ALLOW_MULTICAST=1 says the host is fine.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tools.rig.procs import BusCollector, Proc, bus_args, unique_group  # noqa: E402

CORPUS = ROOT.parent / "shared" / "corpus"


def multicast_allowed() -> bool:
    return os.environ.get("IN_PRIVATE_NETNS") == "1" or os.environ.get("CAN_ALLOW_MULTICAST") == "1"


needs_bus = pytest.mark.skipif(not multicast_allowed(),
                               reason="udp_multicast tests run inside a private network namespace "
                                      "(make test) or with CAN_ALLOW_MULTICAST=1")


class Live:
    def __init__(self, group: str):
        import dbc
        from dbc.bus import open_bus

        self.group = group
        self.db = dbc.load()
        self.bus = open_bus(argparse.Namespace(interface="udp_multicast", channel=group))
        self.collector = BusCollector(self.bus, self.db)
        self.collector.start()
        self.procs: list[Proc] = []

    def spawn(self, name: str, *args: str, env=None) -> Proc:
        module = name.split("#")[0]
        proc = Proc(name, [module, *bus_args("udp_multicast", self.group), *args], env=env)
        self.procs.append(proc)
        return proc

    def ecu(self, *args: str, ready_timeout: float = 30.0) -> Proc:
        proc = self.spawn("ecu", *args)
        proc.wait_for("ready", ready_timeout)
        return proc

    def plant(self, *args: str) -> Proc:
        return self.spawn("plant", "--initial-rest", "0.2", *args)

    @property
    def frames(self):
        return self.collector.frames

    def close(self):
        problems = []
        for proc in self.procs:
            proc.stop()
            if "Traceback" in proc.stderr():
                problems.append(f"{proc.name} printed a traceback:\n{proc.stderr()[-3000:]}")
        self.collector.stop()
        self.bus.shutdown()
        return problems


@pytest.fixture
def live():
    if not multicast_allowed():
        pytest.skip("udp_multicast tests run inside a private network namespace (make test) "
                    "or with CAN_ALLOW_MULTICAST=1")
    harness = Live(unique_group())
    yield harness
    problems = harness.close()
    if problems:
        pytest.fail("\n".join(problems))


@pytest.fixture
def corpus():
    if not CORPUS.is_dir():
        pytest.skip(f"the third-party corpus is not at {CORPUS}")
    return CORPUS
