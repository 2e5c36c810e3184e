"""``shepherd report``: the results pages (tables, figures, readings) rendered from stored runs."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any


def cmd_report(args: argparse.Namespace) -> int:
    from clients.report import render_pages, stale, write

    started = time.perf_counter()
    out = Path(args.out)
    readme = Path(args.readme) if args.readme else None
    texts = render_pages(Path(args.grids), out, readme, figures=not (args.no_figures or args.check))
    if args.check:
        differ = stale(texts)
        for path in differ:
            print(f"{path}: differs from what the stored runs render", file=sys.stderr)
        if differ:
            again = f"shepherd report {args.grids} -o {args.out}"
            print(f"render them again: {again}" + (f" --readme {readme}" if readme else ""))
            return 1
        print(f"{len(texts)} files match the stored runs ({time.perf_counter() - started:.1f} s)")
        return 0
    changed = write(texts)
    for path in changed:
        print(f"wrote {path}")
    figures = "" if args.no_figures else ", figures drawn"
    print(
        f"{len(texts)} files rendered, {len(changed)} changed{figures} "
        f"({time.perf_counter() - started:.1f} s)"
    )
    return 0


def add_commands(sub: Any) -> None:
    rep = sub.add_parser(
        "report",
        help="the results pages (tables, figures, readings) rendered from stored runs",
        description="Render the results pages from the stored runs of experiment grids: "
        "each page's generated blocks are rewritten, the prose around them is kept.",
    )
    rep.add_argument("grids", help="a folder of experiment grids, each with runs/ (docs/grids)")
    rep.add_argument("-o", "--out", required=True, help="the pages' folder (docs/results)")
    rep.add_argument(
        "--readme",
        metavar="PATH",
        help="also render the headline tables of this README (its 'report:headline' block)",
    )
    rep.add_argument("--no-figures", action="store_true", help="draw no PNG; pages and CSVs only")
    rep.add_argument(
        "--check",
        action="store_true",
        help="write nothing; exit 1 naming each page, CSV or README that a render would change",
    )
    rep.set_defaults(func=cmd_report)
