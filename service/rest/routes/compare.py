"""The compare view's data: the curves of several jobs it draws (the seeds of a
group aggregated as mean +- 1 std, ``service.curves``), as JSON or as the CSV of the
same numbers."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request, Response
from pydantic import BaseModel, Field

from service.curves import (
    METRICS,
    Band,
    Series,
    aggregate,
    bands_csv,
    group_label,
    series_csv,
    series_of,
)
from service.rest.deps import READ, ROUTE_CHECKS, StoreDep
from service.rest.errors import PROBLEMS, Problem
from service.rest.public import metrics_rows
from service.store import Job, JobStore

MAX_COMPARED = 100
"""Jobs one comparison reads at most."""
_JOB_IDS = r"^j[0-9a-f]{12}(,j[0-9a-f]{12})*$"

routes = APIRouter(
    prefix="/compare", tags=["compare"], responses=PROBLEMS, dependencies=ROUTE_CHECKS
)


class BandPublic(BaseModel):
    """A group's curve of one metric: mean and std over its seeds, and their number."""

    env_steps: list[int]
    mean: list[float]
    std: list[float]
    n: list[int]


class SeriesPublic(BaseModel):
    """A job's curve of one metric, every value it logged."""

    env_steps: list[int]
    values: list[float]


class ComparedJob(BaseModel):
    id: str
    seed: int
    status: str
    group: str
    curves: dict[str, SeriesPublic]


class ComparedGroup(BaseModel):
    label: str = Field(description="What its seeds share: task, method, guide, supervisor.")
    jobs: list[str]
    curves: dict[str, BandPublic] = Field(
        description="By metric: mean +- std (ddof 0) over the seeds, on a grid spaced by "
        "the schedule's eval_every (evaluations) or train_every (training rows)."
    )


class Comparison(BaseModel):
    metrics: list[str]
    groups: list[ComparedGroup]
    jobs: list[ComparedJob]


JobsQuery = Annotated[
    str | None,
    Query(
        pattern=_JOB_IDS,
        max_length=MAX_COMPARED * 14 - 1,
        description=f"Up to {MAX_COMPARED} job ids, comma-separated (j0123456789ab,j...).",
    ),
]
TaskQuery = Annotated[
    str | None,
    Query(
        min_length=1,
        max_length=200,
        description="Every job of this task (with jobs: "
        "those of the jobs named that are of this task).",
    ),
]


def chosen_jobs(store: JobStore, jobs: str | None, task: str | None) -> list[Job]:
    """The jobs named (in their order, once each), or every job of ``task`` (oldest first,
    the first ``MAX_COMPARED``); with both, the named jobs of that task; with neither, none."""
    if jobs is None:
        if task is None:
            return []
        found, _ = store.page(limit=10_000)
        return [j for j in reversed(found) if j.spec.get("task") == task][:MAX_COMPARED]
    out = []
    for job_id in dict.fromkeys(jobs.split(",")):
        job = store.get(job_id)
        if job is None:
            raise Problem(404, f"query.jobs: no job '{job_id}'")
        if task is None or job.spec.get("task") == task:
            out.append(job)
    return out


@dataclass(frozen=True)
class Curves:
    """What a comparison draws: each job's series and each group's bands, by metric."""

    jobs: list[tuple[Job, str, dict[str, Series]]]
    """Each job, its group's label, its series."""
    groups: list[tuple[str, list[str], dict[str, Band]]]
    """Each group's label, its jobs' ids, its bands; in the order of their first job."""


def curves_of(request: Request, jobs: list[Job]) -> Curves:
    compared: list[tuple[Job, str, dict[str, Series]]] = []
    members: dict[str, list[tuple[Job, dict[str, Series]]]] = {}
    for job in jobs:
        rows = metrics_rows(request, job.id)
        label = group_label(job.spec)
        series = {m: series_of(rows, m) for m in METRICS}
        members.setdefault(label, []).append((job, series))
        compared.append((job, label, series))
    groups = []
    for label, group in members.items():
        bands = {}
        for metric, what in METRICS.items():
            step = min(int(j.spec["schedule"][what.spacing]) for j, _ in group)
            bands[metric] = aggregate([s[metric] for _, s in group], step)
        groups.append((label, [j.id for j, _ in group], bands))
    return Curves(compared, groups)


def comparison(curves: Curves) -> Comparison:
    return Comparison(
        metrics=list(METRICS),
        groups=[
            ComparedGroup(
                label=label, jobs=ids, curves={m: BandPublic(**asdict(b)) for m, b in bands.items()}
            )
            for label, ids, bands in curves.groups
        ],
        jobs=[
            ComparedJob(
                id=job.id,
                seed=int(job.spec["seed"]),
                status=job.status,
                group=label,
                curves={m: SeriesPublic(**asdict(s)) for m, s in series.items()},
            )
            for job, label, series in curves.jobs
        ],
    )


@routes.get("/curves", response_model=Comparison, dependencies=READ)
def compare_curves(
    request: Request, store: StoreDep, jobs: JobsQuery = None, task: TaskQuery = None
) -> Comparison:
    """The jobs' curves against env steps, and per group of seeds (same task, method,
    guide and supervisor) their mean +- 1 std, as the compare view draws them."""
    return comparison(curves_of(request, chosen_jobs(store, jobs, task)))


@routes.get(
    "/curves.csv",
    dependencies=READ,
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}}},
)
def compare_curves_csv(
    request: Request,
    store: StoreDep,
    jobs: JobsQuery = None,
    task: TaskQuery = None,
    seeds: Annotated[
        Literal["mean", "each"],
        Query(description="'mean': each group's mean, std and n; 'each': each job's values."),
    ] = "mean",
) -> Response:
    """The numbers of ``GET /compare/curves`` as CSV: per group
    ``group,metric,env_steps,mean,std,n``, or per job ``job_id,group,metric,env_steps,value``."""
    curves = curves_of(request, chosen_jobs(store, jobs, task))
    if seeds == "mean":
        text = bands_csv((label, bands) for label, _, bands in curves.groups)
    else:
        text = series_csv((job.id, label, series) for job, label, series in curves.jobs)
    disposition = f'attachment; filename="shepherd-compare-{seeds}.csv"'
    return Response(text, media_type="text/csv", headers={"Content-Disposition": disposition})
