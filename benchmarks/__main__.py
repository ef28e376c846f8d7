"""``python -m benchmarks [--quick] [--only SECTION ...] [--out DIR]``: run and write the results."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchmarks import SECTIONS, main_run
from benchmarks._config import Config


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, run the sections, print where the results went."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks",
        description="Speed and tightness of milpreach against its peers; writes results.md and results.json.",
    )
    parser.add_argument("--quick", action="store_true", help="fewer repeats and horizons (a few minutes)")
    parser.add_argument(
        "--only",
        action="append",
        choices=sorted(SECTIONS),
        metavar="SECTION",
        help=f"run only this section (repeatable); one of {', '.join(SECTIONS)}. "
        "The other sections of an existing results.json are kept.",
    )
    parser.add_argument("--out", type=Path, default=None, help="output directory (default: benchmarks/)")
    args = parser.parse_args(argv)
    cfg = Config.preset("quick" if args.quick else "full", out_dir=args.out)
    md = main_run(cfg, only=args.only)
    print(f"[benchmarks] wrote {md} and {md.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
