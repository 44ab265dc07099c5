"""The command-line tools' one error convention: `error: …` on one line and exit 2 for bad
input, 130 when interrupted, a traceback only with --debug."""
from __future__ import annotations

import argparse
import sys


def run_main(run, args, expected: tuple) -> int:
    try:
        return run(args)
    except expected as exc:
        if getattr(args, "debug", False):
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - one line, never a traceback without --debug
        if getattr(args, "debug", False):
            raise
        print(f"error: unexpected {type(exc).__name__}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2



class UsageParser(argparse.ArgumentParser):
    """argparse with the tools' convention for a bad command line: the usage, then one
    `error: …` line on stderr, exit 2 (argparse's own exit status for usage errors)."""

    def error(self, message):
        self.print_usage(sys.stderr)
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)
