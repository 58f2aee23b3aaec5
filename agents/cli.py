"""The `softfinger` command line: one entry point for the project's jobs.

    softfinger contact-sheet --out out/contact_sheet
    softfinger bench-sim
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence


def _contact_sheet(args: argparse.Namespace) -> int:
    from softfinger_env.contact_sheet import make_contact_sheet

    print(f"wrote {make_contact_sheet(args.out)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="softfinger", description="The vision-sensed soft finger: simulate, perceive, control.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("contact-sheet", help="embedded and label views of characteristic bends, as one PNG")
    p.add_argument("--out", default="out/contact_sheet", help="output folder (default: %(default)s)")
    p.set_defaults(func=_contact_sheet)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
