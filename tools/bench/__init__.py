"""Benchmarks (``python -m tools.bench``, see its __main__): the emulator against its budgets and
against the tools users would pick instead.  Run from the source tree; not in the wheel.

ecu: in-process tick costs; bus, live: real processes on udp_multicast; offline: log decoding
and long-log analysis as subprocesses; logs: synthetic traffic; baseline: the per-frame script
that tools.decode is compared with."""
