"""``bench-tool``: the bench engineer's command line.

Exit codes: 0 success, 1 a check or expectation failed, 2 usage error or bad
input (bad file, bad argument), 3 no ECU answering / bus unavailable.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rich.console import Console


def _cmd_demo(args: argparse.Namespace, console: Console) -> int:
    from . import plant_demo
    return plant_demo.run(Path(args.out_dir), console)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bench-tool", description="Bench tool for CNG injector ECUs.")
    sub = ap.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run the demo on the embedded default injector")
    demo.add_argument("--out-dir", default="results/demo", help="where plots and recordings go")
    demo.set_defaults(handler=_cmd_demo)
    try:
        from .identify_cli import add_identify_subcommands
    except ImportError:
        pass
    else:
        add_identify_subcommands(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    console = Console() if sys.stdout.isatty() else Console(width=120)
    args = build_parser().parse_args(argv)
    try:
        return int(args.handler(args, console) or 0)
    except KeyboardInterrupt:
        console.print("interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
