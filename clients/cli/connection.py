"""How the service commands reach the service: ``--url`` and ``--token-file``, with
their defaults from the environment and from what ``shepherd serve`` wrote."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any


def _url(args: argparse.Namespace) -> str:
    from service.settings import DEFAULT_URL

    return str(args.url or os.environ.get("SHEPHERD_URL") or DEFAULT_URL)


def client_for(args: argparse.Namespace) -> Any:
    """A ``ShepherdClient`` of the service this command line names."""
    from clients.client import ShepherdClient

    token_file = Path(args.token_file) if args.token_file else None
    return ShepherdClient(_url(args), token_file=token_file)


def add_service_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--url", help="the service (default $SHEPHERD_URL, else http://127.0.0.1:8000)"
    )
    parser.add_argument(
        "--token-file",
        help="bearer token file (default $SHEPHERD_TOKEN, else the token shepherd serve wrote "
        "in $SHEPHERD_HOME or ~/.shepherd)",
    )
