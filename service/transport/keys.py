"""Names on the wire: a job's key expressions, its token, and the one Zenoh connection config.

Key expressions, under one job's namespace ``shepherd/<job>``:

- ``worker/<id>``: each worker's liveliness token;
- ``worker/<id>/work``: the learner's ``Assign`` messages to that worker;
- ``from/<id>``: a worker's ``EpisodeResult``, ``Heartbeat`` and ``Failure`` messages;
- ``control``: the learner's ``Stop`` to every worker when the job ends;
- ``learner``: the learner's liveliness token: a worker whose learner has been gone for
  ``LEARNER_GRACE_LEASES`` leases ends by itself, in case the ``Stop`` never came.
"""

from __future__ import annotations

import json
import re
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

NAME_PATTERN = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
"""Job and worker ids: no '/', '*' or '$', so they cannot widen a key expression."""


def check_name(name: str, what: str) -> str:
    if not NAME_PATTERN.match(name):
        raise ValueError(f"{what} '{name}' must be 1-64 letters, digits, '_' or '-'")
    return name


@dataclass(frozen=True)
class JobKeys:
    """The key expressions of one job."""

    job: str

    def __post_init__(self) -> None:
        check_name(self.job, "job id")

    @property
    def root(self) -> str:
        return f"shepherd/{self.job}"

    def alive(self, worker: str) -> str:
        return f"{self.root}/worker/{worker}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/worker/*"

    def work(self, worker: str) -> str:
        return f"{self.root}/worker/{worker}/work"

    def from_worker(self, worker: str) -> str:
        return f"{self.root}/from/{worker}"

    @property
    def from_all(self) -> str:
        return f"{self.root}/from/*"

    @property
    def control(self) -> str:
        return f"{self.root}/control"

    @property
    def learner(self) -> str:
        return f"{self.root}/learner"

    def worker_of(self, key: str, prefix: str) -> str | None:
        """The worker id in ``<root>/<prefix>/<id>``, or None for any other key."""
        head = f"{self.root}/{prefix}/"
        if not key.startswith(head):
            return None
        rest = key[len(head) :]
        return rest if NAME_PATTERN.match(rest) else None


@dataclass(frozen=True)
class JobToken:
    """What a worker needs to join a job: its namespace and its secret."""

    job: str
    secret: bytes

    @classmethod
    def new(cls, job: str | None = None) -> JobToken:
        return cls(check_name(job or secrets.token_hex(6), "job id"), secrets.token_bytes(32))

    def dumps(self) -> str:
        return json.dumps({"shepherd_job": self.job, "secret": self.secret.hex()}) + "\n"

    @classmethod
    def loads(cls, text: str, source: str = "token") -> JobToken:
        try:
            data = json.loads(text)
            job, secret = data["shepherd_job"], bytes.fromhex(data["secret"])
        except (ValueError, KeyError, TypeError):
            raise ValueError(f"{source} is not a Shepherd job token") from None
        if len(secret) < 16:
            raise ValueError(f"{source}: the secret is shorter than 16 bytes")
        return cls(check_name(str(job), f"{source}: job id"), secret)

    def write(self, path: Path) -> Path:
        """Written readable by its owner only: the secret admits workers to the job."""
        path.parent.mkdir(parents=True, exist_ok=True)
        path.touch(mode=0o600, exist_ok=True)
        path.chmod(0o600)
        path.write_text(self.dumps())
        return path

    @classmethod
    def read(cls, path: Path) -> JobToken:
        try:
            text = path.read_text()
        except OSError as exc:
            raise ValueError(f"cannot read token file '{path}': {exc.strerror}") from None
        return cls.loads(text, f"token file '{path}'")


def zenoh_config(
    mode: str,
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    lease_s: float = 5.0,
) -> Any:
    """The one connection config of learner and workers: no multicast scouting, explicit
    endpoints, and a transport lease of twice the learner's worker lease: a stopped worker
    is noticed by its silence first (and banned), before Zenoh drops its token."""
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(listen or []))
    config.insert_json5("connect/endpoints", json.dumps(connect or []))
    config.insert_json5("transport/link/tx/lease", str(max(1000, int(2000 * lease_s))))
    return config


def check_endpoint(endpoint: str) -> str:
    """A Zenoh locator such as ``tcp/127.0.0.1:7447``; anything else is a user error."""
    if not re.match(r"^(tcp|udp|tls|quic|ws)/[^\s/]+:\d{1,5}$", endpoint):
        raise ValueError(f"endpoint '{endpoint}' is not of the form tcp/HOST:PORT")
    return endpoint
