"""`python -m plant`: the drivetrain plant on a CAN bus (or into a log file).

Simulates engine starts (plant.simulate) and sends EngineData, IsgData and PlantTruth every
cycle in real time on a python-can bus (default udp_multicast, see dbc.bus), or writes them
as fast as possible to a log file with simulated timestamps (--log).  Prints JSON lines on
stdout: ready, start_begun, start_ended, done.  A vehicle's life (plant.wear): --wear, --step,
--wear-schedule move the damper over the start index, --first-start continues a life in a
new run; each start_begun line then carries its start_index and truth (Keq, f_n, ζ …), and
--truth PATH (default with --log: LOG.truth.json) gets all of them as one JSON.  Bad input: one `error: ...` line on stderr,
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
from .wear import Wear, parse_rate, parse_schedule, parse_step, start_truth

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
    life = p.add_argument_group("a vehicle's life (plant.wear; start indices count from 0)")
    life.add_argument("--wear", action="append", default=[], metavar="NAME=±P%/Nstarts",
                      help="linear wear over the start index, e.g. keq=-8%%/1000starts; NAME: keq, K23, "
                           "K23_stage1, K23_stage2, C23 (repeat)")
    life.add_argument("--step", action="append", default=[], metavar="NAME=±P%@K",
                      help="a sudden change from start index K on, e.g. keq=-30%%@120 (repeat)")
    life.add_argument("--wear-schedule", metavar="CSV|JSON",
                      help="factors at start indices (columns start,NAME…), interpolated linearly")
    life.add_argument("--first-start", type=int, default=None, metavar="K",
                      help="start index of this run's first start (a vehicle's later day; default 0)")
    life.add_argument("--truth", metavar="PATH",
                      help="write each start's true parameters as JSON (default with --log and a life "
                           "option: LOG.truth.json)")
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


MAX_SCHEDULE_BYTES = 16 << 20


def life_of(args) -> Wear | None:
    """The --wear/--step/--wear-schedule/--first-start options as a plant.wear.Wear (None: none given)."""
    if not (args.wear or args.step or args.wear_schedule or args.first_start is not None):
        return None
    if args.first_start is not None and not 0 <= args.first_start <= 10 ** 9:
        raise UsageError(f"--first-start {args.first_start}: must be 0 … 1e9")
    schedule = ()
    if args.wear_schedule:
        from dbc.files import read_text_file
        try:
            text = read_text_file(args.wear_schedule, MAX_SCHEDULE_BYTES)
        except OSError as exc:
            raise UsageError(f"{args.wear_schedule}: cannot read: {exc.strerror or exc}") from None
        except UnicodeDecodeError:
            raise UsageError(f"{args.wear_schedule}: not UTF-8 text") from None
        schedule = parse_schedule(text, args.wear_schedule)
    return Wear(tuple(parse_rate(w) for w in args.wear), tuple(parse_step(s) for s in args.step),
                schedule, args.first_start or 0)


def write_truth(path, wear: Wear, params: PlantParams, starts: list) -> None:
    document = {"wear": wear.to_dict(), "params": params.to_dict(), "starts": starts}
    try:
        with open(path, "w", encoding="utf-8") as f:
            json.dump(plain(document), f, indent=1)
    except OSError as exc:
        raise UsageError(f"{path}: cannot write the truth: {exc.strerror or exc}") from None


def emit(event: dict) -> None:
    sys.stdout.write(json.dumps(plain(event)) + "\n")
    sys.stdout.flush()


def run(args) -> int:
    params = load_params(args.params) if args.params else PlantParams()
    if args.describe:
        emit(describe(params))
        return 0
    cycle_s = args.cycle_ms / 1000.0
    wear = life_of(args)
    if wear is None and args.truth:
        wear = Wear()
    if wear is not None:
        wear.check(params.drivetrain, args.starts)     # every start's drivetrain in range, before any frame
    truth_path = args.truth or (f"{args.log}.truth.json" if args.log and wear is not None else None)
    truths = []

    def on_event(event: dict) -> None:
        if wear is not None and event["event"] == "start_begun":
            n = wear.first_start + event["start_id"] - 1
            event = {**event, "start_index": n,
                     "truth": start_truth(wear.drivetrain(params.drivetrain, n))}
            truths.append({k: event[k] for k in ("start_id", "start_index", "t")}
                          | {"factors": wear.factors(n), **event["truth"]})
        emit(event)
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(True))
    signer = secoc.Signer(secoc.load_key(args.auth)) if args.auth is not None else None
    encoder = can_front.FrameEncoder(dbc.load(), signer=signer)
    samples = simulate(params, starts=args.starts, idle_s=args.idle, cycle_s=cycle_s,
                       disturbances=Disturbances(args.speed_noise_rpm, args.isg_disturbance_nm,
                                                 args.seed),
                       initial_rest_s=args.initial_rest, wear=wear)
    ready = {"event": "ready", "cycle_ms": args.cycle_ms, **({"auth": secoc.PROFILE} if signer else {})}
    try:
        if args.log:
            stats = can_front.write_log(
                args.log, samples, encoder, on_event=on_event, should_stop=lambda: bool(stop),
                on_open=lambda: emit({**ready, "interface": "log", "channel": str(args.log)}))
        else:
            bus = dbc_bus.open_bus(args)
            try:
                emit({**ready, **dbc_bus.bus_description(bus, args)})
                stats = can_front.send_realtime(bus, samples, encoder, cycle_s, on_event=on_event,
                                                should_stop=lambda: bool(stop))
            finally:
                bus.shutdown()
    finally:
        if truth_path is not None:
            write_truth(truth_path, wear, params, truths)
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
