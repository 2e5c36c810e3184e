"""The API's records: what a client sends (``JobCreate``), what it is shown (``JobPublic``
and the pages, workers and health), apart from what the store keeps (``service.store.Job``,
a spec as JSON and the job's bookkeeping)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field, computed_field

# The estimators register their settings, which a job spec's supervisor section names.
import supervisor.estimators  # noqa: F401
from agent.config import TrainConfig
from agent.guidance import method_of
from service.progress import Progress
from service.settings import MAX_LOCAL_WORKERS

Status = Literal["queued", "running", "stopping", "succeeded", "failed", "stopped"]


class JobCreate(TrainConfig):
    """A job: its spec (``shepherd train --config``'s), and where its episodes are simulated.

    ``workers`` is the job's and not the spec's: the episodes, and so the run's metrics, are
    the same on workers as in the job process, and a resume on other workers must not
    disagree with the stored run."""

    workers: int | None = Field(
        None,
        ge=0,
        le=MAX_LOCAL_WORKERS,
        description="Local simulator worker processes over Zenoh (0: the job process collects "
        "its own episodes; default: the service's --workers). With workers, remote ones may "
        "join through the service's router (shepherd serve --worker-listen).",
    )

    def spec(self) -> TrainConfig:
        return TrainConfig.model_validate(self.model_dump(exclude={"workers"}))


BUILT_IN = "built-in"
"""How a job's guides name the task's built-in guide."""


class JobGuides(BaseModel):
    """Which controller a job imitates and which takes over, as its spec names them."""

    imitated: str | None
    """The guide its method imitates (an import path, or 'built-in'); None: it imitates none."""
    fallback: str | None
    """The guide its supervisor hands control to (the same, or supervisor.guide); None:
    unsupervised."""

    @classmethod
    def of(cls, spec: TrainConfig) -> JobGuides:
        imitated = None
        if method_of(spec.method).needs_guide:
            imitated = spec.guidance.guide or BUILT_IN
        fallback = (spec.fallback_guide or BUILT_IN) if spec.supervisor.enabled else None
        return cls(imitated=imitated, fallback=fallback)


class JobPublic(BaseModel):
    id: str
    status: Status
    reason: str | None
    spec: TrainConfig
    workers: int
    """Its local simulator worker processes (0: it collects in its own process)."""
    node: str | None = None
    """The Ray node its process runs on or last ran on (``ip (node id)``); None on the
    service's own machine, or while the cluster has not placed it yet."""
    attempts: int
    """How many times a process was started for it (a resume after a restart adds one)."""
    created_at: float
    started_at: float | None
    finished_at: float | None
    progress: Progress
    has_checkpoint: bool = False
    """Whether its run has a checkpoint yet: its plot of the RoA and its video need one."""

    @computed_field  # type: ignore[prop-decorator]
    @property
    def guides(self) -> JobGuides:
        """The guide it imitates and the one that takes over."""
        return JobGuides.of(self.spec)


class JobPage(BaseModel):
    items: list[JobPublic]
    total: int
    limit: int
    offset: int


class MetricsPage(BaseModel):
    job_id: str
    rows: list[dict[str, Any]]
    next_after_step: int | None
    """Pass as ``after_step`` for the next page; None when this page reaches the end so far."""


class Worker(BaseModel):
    kind: Literal["job-process", "simulator"]
    """A running job's ``shepherd train`` process, or one of its simulator workers."""
    job_id: str
    pid: int | None
    """The process id on its machine; None for a remote simulator worker, or a job
    process that waits for a cluster's node."""
    node: str | None = None
    """A job process's Ray node (``ip (node id)``); None on the service's machine."""
    started_at: float | None = None
    """When the service started the job process (simulator workers: None)."""
    worker_id: str | None = None
    """A simulator worker's id (``local0-PID`` for the job's own, else the remote's)."""
    live: bool = True
    """A simulator worker that was lost (its process exited, it went silent) is not."""
    episodes: int | None = None
    """Episodes the job took from the simulator worker so far."""
    lost: str | None = None
    """Why the job lost the simulator worker."""


class Workers(BaseModel):
    workers: list[Worker]
    worker_listen: list[str]
    """Where remote simulator workers connect (shepherd serve --worker-listen); empty: none."""
    note: str


class WorkerToken(BaseModel):
    """The job's token file for ``shepherd worker --token-file``: it admits a worker to the
    job, so only the service's token holders get it."""

    shepherd_job: str
    secret: str
    connect: list[str]
    """The service's endpoints for workers, as it listens (replace 0.0.0.0 with its host)."""


class Health(BaseModel):
    status: Literal["ok", "cluster-lost"]
    """``cluster-lost``: the Ray cluster's head stopped answering (``--ray``)."""
    jobs: dict[str, int]
    max_jobs: int
    cluster: str | None = None
    """The Ray cluster's address (``--ray``); None on one machine."""
    cluster_lost: str | None = None
    """Why the cluster is gone, once its head stopped answering."""
