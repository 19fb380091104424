"""The `spom` command. Each subcommand registers its own arguments next to its handler
(cli/<command>.py); problems the user can fix print one line and exit with code 2."""

from __future__ import annotations

import argparse
import sys

from spom.errors import SpomError
from spom.version import __version__


def build_parser() -> argparse.ArgumentParser:
    from spom.cli import (bench, compare, data, demo, ensemble, evaluate, features, judge, label, narrate, predict,
                          push, serve, train, video)

    p = argparse.ArgumentParser(prog="spom", description="Success prediction for robot manipulation "
                                "(Contrastive λ-Repformer).")
    p.add_argument("--quiet", action="store_true", help="print warnings and results only")
    p.add_argument("--log-level", default=None, help="DEBUG, INFO (default), WARNING or ERROR")
    p.add_argument("--version", action="version", version=f"spom {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for command in (data, train, ensemble, evaluate, compare, predict, video, serve, narrate, features, label, judge,
                    bench, demo, push):
        command.register(sub)
    return p


def main(argv=None) -> int:
    from spom import runlog

    args = build_parser().parse_args(argv)
    try:
        runlog.configure(args.log_level or ("WARNING" if args.quiet else "INFO"))
        if hasattr(args, "threads"):  # subcommands that register runtime_args (cli/common.py)
            from spom.threads import set_threads

            set_threads(args.threads)
        args.func(args)
    except SpomError as e:
        print(f"spom: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("spom: interrupted", file=sys.stderr)
        return 130
    return 0
