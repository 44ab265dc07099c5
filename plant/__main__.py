"""`python -m plant`: the drivetrain plant on a CAN bus (or into a log file).

Simulates engine starts (plant.simulate) and sends EngineData, IsgData and PlantTruth every
cycle in real time on a python-can bus (default udp_multicast, see dbc.bus), or writes them
as fast as possible to a log file with simulated timestamps (--log).  Prints JSON lines on
stdout: ready, start_begun, start_ended, done.  Bad input: one `error: ...` line on stderr,
exit 2 (--debug: with traceback).  SIGINT/SIGTERM: stop, close the bus/log, print done, exit 0.
"""
from __future__ import annotations

import os

# one BLAS thread: the small matrices here gain nothing from threads, and OpenBLAS's thread pool
# costs tens of ms per call on a loaded 2-core machine (measured by tools.bench: 79 ms vs 0.7 ms)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import signal
import sys
import traceback

import can

import dbc
from dbc import bus as dbc_bus
from dbc import secoc
from dbc.cli import prog
from dbc.errors import UsageError

from . import can_front
from .params import ParamsError, PlantParams, load_params
from .simulate import DEFAULT_STEP_S, Disturbances, simulate
from .summary import describe, plain

DEFAULT_CYCLE_MS = 10.0   # DBC GenMsgCycleTime of EngineData / IsgData / PlantTruth
EXIT_USAGE = 2
MAX_PAUSE_S = 3600.0      # --idle / --initial-rest: an hour between starts (1e308 s with --log never ended)


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=prog("plant"), description=__doc__.split("\n\n")[1])
    p.add_argument("--params", metavar="PATH", help="drivetrain/scenario parameters (JSON or TOML)")
    p.add_argument("--starts", type=int, default=3, help="number of engine starts (default %(default)s)")
    p.add_argument("--idle", type=float, default=1.0, metavar="SECONDS",
                   help="time at idle after each start before the engine is stopped (s, default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed of noise and disturbance (default %(default)s)")
    p.add_argument("--speed-noise-rpm", type=float, default=0.0, metavar="X",
                   help="σ of Gaussian noise on both speed readings (rpm)")
    p.add_argument("--isg-disturbance-nm", type=float, default=0.0, metavar="X",
                   help="σ of an unmeasured ISG torque disturbance (N·m)")
    p.add_argument("--cycle-ms", type=float, default=DEFAULT_CYCLE_MS, metavar="MS",
                   help="send cycle (ms), 1..20 and a multiple of the 0.5 ms integration step; "
                        "10 ms is the usual cycle of powertrain speed messages and the DBC's "
                        "GenMsgCycleTime (default %(default)s)")
    p.add_argument("--initial-rest", type=float, default=None, metavar="SECONDS",
                   help="rest before the first start (s; default: the scenario's rest_time_s)")
    p.add_argument("--describe", action="store_true",
                   help="print the modal analysis and parameters as JSON; no bus is opened")
    p.add_argument("--log", metavar="PATH",
                   help="write frames to a log file instead of a bus (format by suffix: "
                        ".log candump, .asc, .blf, .csv, .trc …; simulated timestamps)")
    p.add_argument("--auth", metavar="KEYFILE",
                   help="send EngineData and IsgData SecOC-authenticated (needs --fd and the 'auth' extra): "
                        "AES-128-CMAC with the key in KEYFILE (16 raw bytes or 32 hex digits, mode 600); "
                        "layout: dbc/powertrain_secoc.dbc")
    p.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    dbc_bus.add_bus_arguments(p)
    return p


def check_args(args) -> None:
    cycle2 = args.cycle_ms * 2.0
    if not (1.0 <= args.cycle_ms <= 20.0) or abs(cycle2 - round(cycle2)) > 1e-9:
        raise UsageError(f"--cycle-ms {args.cycle_ms:g}: must be 1..20 ms and a multiple of "
                         f"{DEFAULT_STEP_S * 1e3:g} ms")
    if args.starts < 1:
        raise UsageError(f"--starts {args.starts}: must be ≥ 1")
    if args.auth is not None and not getattr(args, "fd", False):
        raise UsageError("--auth needs --fd: the secured frames are 20-byte CAN FD frames")
    for name, top in (("idle", MAX_PAUSE_S), ("initial_rest", MAX_PAUSE_S),
                      ("speed_noise_rpm", 1e4), ("isg_disturbance_nm", 1e4)):
        value = getattr(args, name)
        if value is not None and not 0.0 <= value <= top:   # also rejects NaN
            raise UsageError(f"--{name.replace('_', '-')} {value}: must be 0 … {top:g}")


def emit(event: dict) -> None:
    sys.stdout.write(json.dumps(plain(event)) + "\n")
    sys.stdout.flush()


def run(args) -> int:
    params = load_params(args.params) if args.params else PlantParams()
    if args.describe:
        emit(describe(params))
        return 0
    cycle_s = args.cycle_ms / 1000.0
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(True))
    signer = secoc.Signer(secoc.load_key(args.auth)) if args.auth is not None else None
    encoder = can_front.FrameEncoder(dbc.load(), signer=signer)
    samples = simulate(params, starts=args.starts, idle_s=args.idle, cycle_s=cycle_s,
                       disturbances=Disturbances(args.speed_noise_rpm, args.isg_disturbance_nm,
                                                 args.seed),
                       initial_rest_s=args.initial_rest)
    ready = {"event": "ready", "cycle_ms": args.cycle_ms, **({"auth": secoc.PROFILE} if signer else {})}
    if args.log:
        stats = can_front.write_log(
            args.log, samples, encoder, on_event=emit, should_stop=lambda: bool(stop),
            on_open=lambda: emit({**ready, "interface": "log", "channel": str(args.log)}))
    else:
        bus = dbc_bus.open_bus(args)
        try:
            emit({**ready, **dbc_bus.bus_description(bus, args)})
            stats = can_front.send_realtime(bus, samples, encoder, cycle_s, on_event=emit,
                                            should_stop=lambda: bool(stop))
        finally:
            bus.shutdown()
    emit({"event": "done", "frames": stats.frames, "late_cycles": stats.late_cycles,
          "clamped": encoder.clamped})
    return 0


def main(argv=None) -> int:
    parser = build_parser()
    debug = "--debug" in (sys.argv[1:] if argv is None else argv)
    try:
        args = parser.parse_args(argv)
        check_args(args)
        return run(args)
    except (UsageError, ParamsError, dbc.DbcError, dbc_bus.BusError,
            can_front.FrontError) as exc:
        if debug:
            traceback.print_exc()
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_USAGE
    except can.CanError as exc:      # the bus failed while sending
        if debug:
            traceback.print_exc()
        print(f"error: CAN send failed: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
