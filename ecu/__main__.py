"""python -m ecu — the torsional-vibration ECU on a CAN bus (JSON lines on stdout)."""
from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import sys

# A 20 ms real-time task with tiny matrices: BLAS worker threads only add contention (on a
# loaded 2-core machine OpenBLAS's spinning threads made one post-start analysis take 56 ms of
# CPU instead of 3-7).  Set before numpy is first imported; the environment can still override.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


SPIN_S = 0.002       # = ecu.realtime.SPIN_S (not imported here: numpy must not load before the env above)
PREWARM_S = 0.0015   # = ecu.service.PREWARM_S (likewise)


def build_parser() -> argparse.ArgumentParser:
    from dbc.bus import add_bus_arguments
    from dbc.cli import prog

    p = argparse.ArgumentParser(
        prog=prog("ecu"),
        description="Observe engine starts on the CAN bus (EngineData, IsgData), estimate the "
                    "torsional-damper torque every 20 ms tick, and after each start send the "
                    "resonance, natural frequency and learned drivetrain parameters as CAN frames.")
    add_bus_arguments(p)
    p.add_argument("--dbc", metavar="PATH", help="CAN database (default: the bundled dbc/powertrain.dbc)")
    p.add_argument("--params", metavar="PATH", help="nominal observer-model parameters (JSON/TOML): "
                   "keq, gear_ratio, inertia_isg, inertia_ice, backlash_angle, damper_* …")
    p.add_argument("--store", metavar="PATH", help="the store (SQLite, created if absent): every start's "
                   "report, a start id that goes on across restarts, the learned set loaded at start-up as "
                   "the initial model; locked (one ECU per store); a JSON store of earlier versions is imported "
                   "(kept as PATH.json-migrated-TIME), a corrupt one moved aside (PATH.corrupt-TIME); a "
                   "symbolic link is refused. Look inside: python -m ecu.store dump PATH")
    p.add_argument("--identify", action="store_true",
                   help="blind: no nominal model; the first start identifies the drivetrain from its own "
                        "samples (linear chain), later starts run on what was learned (excludes --params)")
    p.add_argument("--max-starts", type=int, metavar="N", help="exit after N analysed starts")
    p.add_argument("--tick-ms", type=float, default=20.0, help="tick period in ms (default 20)")
    p.add_argument("--no-learn", action="store_true", help="keep the nominal parameters (fixed-parameter ESKF)")
    p.add_argument("--vpo", type=int, default=15, help="CWT voices per octave (default 15, as the paper)")
    p.add_argument("--auth", metavar="KEYFILE",
                   help="accept only SecOC-authenticated input frames (needs --fd and the 'auth' extra): "
                        "AES-128-CMAC with the key in KEYFILE (16 raw bytes or 32 hex digits, mode 600); "
                        "layout: dbc/powertrain_secoc.dbc")
    p.add_argument("--gear-ratio-tolerance", type=float, default=0.3, metavar="PCT",
                   help="a learned gear ratio more than PCT %% off the nominal one is quarantined, not "
                        "learned (default 0.3: i is a design datum; 0 turns the check off)")
    p.add_argument("--sched-fifo", type=int, metavar="PRIO",
                   help="real time: run under SCHED_FIFO at PRIO (1-99) with all memory locked (mlockall) "
                        "where the OS permits it (root, CAP_SYS_NICE or RLIMIT_RTPRIO); a 'warning:' line "
                        "on stderr for each step it refuses, the ECU then runs without it")
    p.add_argument("--cpus", metavar="LIST", help="with --sched-fifo: pin the ECU to these CPUs (e.g. 1 or 0,1)")
    p.add_argument("--spin-ms", type=float, metavar="MS",
                   help=f"the cyclic frames' send point: sleep until MS before it, spin the rest "
                        f"(default {1000 * SPIN_S:g}, at most half of --tick-ms; 0: sleep only)")
    p.add_argument("--prewarm-ms", type=float, metavar="MS",
                   help=f"wake MS before each tick and run its work once on scratch copies, so that the "
                        f"tick finds it in the CPU's caches (default {1000 * PREWARM_S:g}, at most half of "
                        f"--tick-ms; 0: off)")
    p.add_argument("--idle-rx", action=argparse.BooleanOptionalAction, default=True,
                   help="between ticks, wait on the bus and check and decode each frame as it arrives; "
                        "the tick then feeds its samples to the estimator (default); --no-idle-rx: sleep, and "
                        "the tick receives and decodes every frame itself")
    p.add_argument("--gc", choices=("quiet", "auto"), default="quiet",
                   help="quiet (default): Python's garbage collector runs only right after the cyclic "
                        "sends; auto: whenever the interpreter decides")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except KeyboardInterrupt:
        return 0
    except Exception as exc:
        if args.debug:
            raise
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


def run(args) -> int:
    import dataclasses

    import dbc
    from dbc import secoc
    from dbc.bus import bus_description, open_bus

    from . import identify, realtime
    from .analysis import AnalysisConfig
    from .model import DrivetrainModel, load_model
    from .pipeline import EcuPipeline
    from .plausibility import JUMP_PARAMS, Plausibility
    from .service import EcuService
    from .store import Store, StoreCorrupt

    if args.max_starts is not None and args.max_starts < 1:
        raise ValueError("--max-starts must be ≥ 1")
    if not 1.0 <= args.tick_ms <= 1000.0:
        raise ValueError("--tick-ms must be between 1 and 1000")
    if not 0.0 <= args.gear_ratio_tolerance <= 100.0:
        raise ValueError("--gear-ratio-tolerance must be between 0 and 100 (%)")
    if args.sched_fifo is not None and not 1 <= args.sched_fifo <= 99:
        raise ValueError("--sched-fifo must be between 1 and 99")
    if args.spin_ms is None:            # the defaults fit any tick
        args.spin_ms = min(1000 * SPIN_S, args.tick_ms / 2)
    if args.prewarm_ms is None:
        args.prewarm_ms = min(1000 * PREWARM_S, args.tick_ms / 2)
    if not 0.0 <= args.spin_ms <= args.tick_ms / 2:
        raise ValueError("--spin-ms must be between 0 and half of --tick-ms")
    if not 0.0 <= args.prewarm_ms <= args.tick_ms / 2:
        raise ValueError("--prewarm-ms must be between 0 and half of --tick-ms")
    cpus = None
    if args.cpus is not None:
        try:
            cpus = {int(c) for c in args.cpus.split(",")}
        except ValueError:
            raise ValueError(f"--cpus: not a comma-separated list of CPU numbers: {args.cpus!r}") from None
    db = dbc.load(args.dbc)
    try:        # what the ECU receives and sends, checked before the bus is opened
        dbc.require_messages(db, {n: sig for n, sig in dbc.CONTRACT.items() if n != dbc.PLANT_TRUTH})
        dbc.check_input_cycles(db)
    except dbc.DbcError as exc:
        raise dbc.DbcError(f"DBC file {args.dbc or dbc.DBC_PATH}: {exc}") from None
    verifier = None
    if args.auth is not None:       # before the bus: a bad key file is one error line
        if not getattr(args, "fd", False):
            raise ValueError("--auth needs --fd: the secured input frames are 20-byte CAN FD frames")
        verifier = secoc.Verifier(secoc.load_key(args.auth))
    if args.identify and args.params:
        raise ValueError("--identify (blind) and --params (a nominal model) exclude each other")
    try:
        model = load_model(args.params) if args.params else DrivetrainModel()
        if args.identify:       # what a store's learned values apply to: the linear fallback
            model = identify.placeholder()
    except RecursionError:      # json/tomllib on absurdly nested input (ecu.model lets it through)
        raise ValueError(f"{args.params}: not a valid parameter file: nested too deeply") from None
    nominal_ratio = None if args.identify else model.gear_ratio      # the design datum, before the store
    store = None
    from_store = False
    if args.store:      # a locked, linked, special or unreadable store: exit 2 (the file left as it is)
        store = Store(args.store)
        try:
            store.load()
        except StoreCorrupt as exc:     # moved aside: a fresh store at the path
            print(json.dumps({"event": "fault", "fault": f"{exc}; using the nominal parameters",
                              "moved_to": str(exc.moved_to)}), flush=True)
            store = Store(args.store)
            store.load()
        if store.migrated_to is not None:
            print(json.dumps({"event": "store_migrated", "store": str(store.path), "starts": store.migrated_starts,
                              "json_kept_as": str(store.migrated_to)}), flush=True)
        if store.learned:
            model = store.apply(model)
            from_store = True
    tolerance = args.gear_ratio_tolerance / 100.0 or None
    pipeline = EcuPipeline(model=model, learn=not args.no_learn, identify=args.identify and not from_store,
                           analysis_config=dataclasses.replace(AnalysisConfig(), voices_per_octave=args.vpo),
                           plausibility=Plausibility(gear_ratio_tolerance=tolerance), nominal_gear_ratio=nominal_ratio)
    if store is not None:       # the start-to-start check continues on the stored accepted sets
        pipeline.seed_history([{k: h.get(k) for k in JUMP_PARAMS}
                               for h in store.recent_learned(pipeline.plausibility.history)])
    if from_store:
        pipeline.model_source = "learned"
    try:
        bus = open_bus(args)
    except BaseException:
        if store is not None:
            store.close()
        raise
    service = EcuService(bus, pipeline, db=db, store=store, max_starts=args.max_starts,
                         tick_s=args.tick_ms / 1000.0, verifier=verifier)

    def stop(signum, frame):
        service.stop_requested = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    # everything allocated so far (imports, warmed matrices) lives as long as the process: out of
    # the collector's reach, so that a full collection mid-run does not walk ~10⁵ objects (ms)
    gc.collect()
    gc.freeze()
    realtime.set_timer_slack()      # the kernel wakes the send point's sleep on time, not 50 µs later
    warnings = realtime.make_realtime(args.sched_fifo, cpus) if args.sched_fifo is not None else []
    for line in warnings:
        print(f"warning: {line}", file=sys.stderr, flush=True)
    try:
        service.emit({"event": "ready", **bus_description(bus, args), "tick_ms": args.tick_ms,
                      **({"auth": secoc.PROFILE} if verifier else {}),
                      "model": model.as_dict(), "from_store": from_store,
                      "timing": {"sched_fifo": args.sched_fifo if args.sched_fifo is not None and not any(
                          w.startswith("SCHED_FIFO") for w in warnings) else None,
                          "spin_ms": args.spin_ms, "prewarm_ms": args.prewarm_ms, "idle_rx": args.idle_rx,
                          "gc": args.gc}})
        service.run(spin_s=args.spin_ms / 1000.0, quiet_gc=args.gc == "quiet", prewarm_s=args.prewarm_ms / 1000.0,
                    idle_rx=args.idle_rx)
    finally:
        bus.shutdown()
        if store is not None:
            store.close()
        service.emit({"event": "stopped", **service.summary()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
