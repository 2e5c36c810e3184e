"""``shepherd router``: a Zenoh router for learners and workers on several machines.

Any Zenoh router serves (``zenohd``); this one needs nothing beyond Shepherd's own install.
Learners (``shepherd train --connect``) and workers (``shepherd worker --connect``) point
at it; it forwards frames and liveliness tokens and reads none of them.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from service.transport.keys import check_endpoint, zenoh_config

log = logging.getLogger("shepherd.router")


def serve_router(listen: list[str], stop: threading.Event) -> None:
    """Route until ``stop`` is set."""
    import zenoh

    with zenoh.open(zenoh_config("router", listen=listen)):
        log.info("routing on %s", ", ".join(listen))
        while not stop.wait(0.5):
            pass


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="where learners and workers connect, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )


def main_from_args(args: argparse.Namespace) -> int:
    listen = [check_endpoint(e) for e in args.listen]
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    serve_router(listen, stop)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point without the CLI's imports (no torch): ``python -m clients.router``."""
    parser = argparse.ArgumentParser(prog="shepherd router")
    add_arguments(parser)
    try:
        return main_from_args(parser.parse_args(argv))
    except ValueError as exc:
        print(f"shepherd router: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
