"""The service's settings, validated when it starts, and where its bearer token comes from."""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    ValidationError,
    field_validator,
    model_validator,
)

from agent.config import ConfigError
from service.transport.keys import check_endpoint

DEFAULT_URL = "http://127.0.0.1:8000"
TOKEN_ENV = "SHEPHERD_TOKEN"
MAX_LOCAL_WORKERS = 64
"""The most local worker processes one job may ask for on any machine: each is a simulator
process on the service's machine, and a typo of 1000 should not start a thousand. The
service's own cap, ``max_workers_per_job``, is lower by default."""


def _cores() -> int:
    return len(os.sched_getaffinity(0))


def default_workers_per_job() -> int:
    """One per core, and at least 2 (the README's ``--workers 2`` runs anywhere)."""
    return min(max(2, _cores()), MAX_LOCAL_WORKERS)


def default_data_dir() -> Path:
    """``$SHEPHERD_HOME``, else ``~/.shepherd``: the job store, run directories, token."""
    return Path(os.environ.get("SHEPHERD_HOME") or Path.home() / ".shepherd")


class ServiceSettings(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    data_dir: Path = Field(description="Holds jobs.sqlite, runs/ (one run directory per job).")
    token: SecretStr = Field(description="Bearer token required by every mutating endpoint.")
    host: str = Field("127.0.0.1", min_length=1, description="Address to listen on.")
    port: int = Field(8000, ge=0, le=65535, description="Port to listen on (0: any free one).")
    max_jobs: int = Field(
        default_factory=_cores,
        ge=0,
        description="Job processes at once (default: one per core, as each trains on one "
        "torch thread); the rest wait queued. 0 accepts jobs and starts none.",
    )
    open_reads: bool = Field(False, description="Serve GET endpoints without the token.")
    guide_modules: tuple[str, ...] = Field(
        (),
        description="Packages or modules whose guides a job may name by import path "
        "(guidance.guide); importing runs the module's code in the service, so none are "
        "allowed unless listed. Built-in guides need no listing.",
    )
    task_modules: tuple[str, ...] = Field(
        (),
        description="Packages or modules whose tasks a job may name by import path "
        "(task: package.module:EnvId-v0); importing runs the module's code in the service, so "
        "none are allowed unless listed. Gymnasium ids and built-in tasks need no listing.",
    )
    poll_seconds: float = Field(
        0.5, gt=0.0, le=10.0, description="How often the job runner looks at its processes."
    )
    stop_grace_seconds: float = Field(
        60.0, gt=0.0, description="How long a stopping job may take before it is killed."
    )
    workers: int = Field(
        0,
        ge=0,
        le=MAX_LOCAL_WORKERS,
        description="Local simulator worker processes of a job whose spec names none "
        "(0, the default: the job process collects its own episodes, as shepherd train does; "
        "a job that asks for workers gets them, and remote ones may join it).",
    )
    max_workers_per_job: int = Field(
        default_factory=default_workers_per_job,
        ge=0,
        le=MAX_LOCAL_WORKERS,
        description="The most local simulator worker processes a job may ask for (default: "
        "one per core, at least 2); a spec over it is refused (422).",
    )
    max_workers_total: int = Field(
        default_factory=lambda: 2 * default_workers_per_job(),
        ge=0,
        description="The most local simulator worker processes of all running jobs together "
        "(default: twice the per-job cap); a queued job waits until its workers fit.",
    )
    max_layer_width: int = Field(
        4096,
        ge=1,
        description="The widest hidden layer a job's networks may have (td3.hidden): a job "
        "allocates its networks, their targets and Adam's state on this machine.",
    )
    max_hidden_layers: int = Field(
        8, ge=1, description="The most hidden layers a job's networks may have (td3.hidden)."
    )
    max_batch_size: int = Field(
        4096, ge=1, description="The largest minibatch a job may train on (td3.batch_size)."
    )
    max_replay_capacity: int = Field(
        10_000_000,
        ge=1000,
        description="The most transitions a job's replay buffer may hold (replay.capacity; "
        "the paper's is 1e6).",
    )
    storage: Path | None = Field(
        None,
        description="Where the jobs' run directories and logs live (STORAGE/runs); default "
        "the data directory. With ray_address, a filesystem every node of the cluster shares.",
    )
    ray_address: str | None = Field(
        None,
        min_length=1,
        description="The Ray cluster whose nodes run the jobs (auto: the one started on this "
        "machine; needs the cluster extra); each job holds 1 + its workers' CPUs and Ray "
        "queues what does not fit, so max_jobs does not apply. None: this machine.",
    )
    worker_listen: tuple[str, ...] = Field(
        (),
        description="Zenoh endpoints (tcp/HOST:PORT) of a router the service runs for "
        "remote simulator workers; every job with workers reaches them through it.",
    )

    @field_validator("guide_modules", "task_modules")
    @classmethod
    def _module_names(cls, names: tuple[str, ...]) -> tuple[str, ...]:
        for name in names:
            if not all(part.isidentifier() for part in name.split(".")):
                raise ValueError(f"'{name}' is not a module name (package or package.module)")
        return names

    @field_validator("worker_listen")
    @classmethod
    def _endpoints(cls, endpoints: tuple[str, ...]) -> tuple[str, ...]:
        for endpoint in endpoints:
            check_endpoint(endpoint)  # ValueError: reported naming the field
        return endpoints

    @model_validator(mode="after")
    def _default_workers_within_cap(self) -> ServiceSettings:
        if self.workers > self.max_workers_per_job:
            raise ValueError(
                f"workers: {self.workers} is over max_workers_per_job ({self.max_workers_per_job})"
            )
        if self.max_workers_total < self.max_workers_per_job:
            raise ValueError(
                f"max_workers_total: {self.max_workers_total} is below max_workers_per_job "
                f"({self.max_workers_per_job}): a job at the per-job cap could never start"
            )
        return self

    @property
    def store_path(self) -> Path:
        return self.data_dir / "jobs.sqlite"

    @property
    def runs_root(self) -> Path:
        """What the jobs' run directories are under (``runs_root/runs/JOB``)."""
        return self.storage or self.data_dir

    @classmethod
    def build(cls, **values: object) -> ServiceSettings:
        try:
            return cls.model_validate(values)
        except ValidationError as exc:
            bad = "; ".join(
                ": ".join(
                    [
                        *([".".join(str(p) for p in e["loc"])] if e["loc"] else []),
                        e["msg"].removeprefix("Value error, "),
                    ]
                )
                for e in exc.errors()
            )
            raise ConfigError(f"service settings: {bad}") from None


def read_token(token_file: Path | None = None, data_dir: Path | None = None) -> str | None:
    """``$SHEPHERD_TOKEN``, else the token file (default ``DATA_DIR/token``), else None."""
    if os.environ.get(TOKEN_ENV):
        return os.environ[TOKEN_ENV].strip()
    path = token_file or (data_dir or default_data_dir()) / "token"
    try:
        token = path.read_text().strip()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise ConfigError(f"cannot read token file '{path}': {exc.strerror}") from None
    return token or None


def service_token(token_file: Path | None, data_dir: Path) -> str:
    """The token a service starts with: as ``read_token``, and for local use one made and
    written to ``DATA_DIR/token`` (mode 0600) for the CLI to read, if none exists."""
    token = read_token(token_file, data_dir)
    if token is not None:
        return token
    if token_file is not None:
        raise ConfigError(f"token file '{token_file}' does not exist")
    path = data_dir / "token"
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token
