"""What a job must pass before it is stored: what ``shepherd train`` would refuse before
training (an unknown task, a guide that does not resolve), and the service's own rule on
which modules a task or a guide may be imported from."""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache

from agent.config import TrainConfig
from agent.guidance import method_of
from controllers.guides import GuideError, Proficiency, resolve_guide
from controllers.registry import split_task_id
from controllers.tasks import GymTask, UnknownTaskError
from service.rest.errors import Problem


@cache
def _known_task(env_id: str) -> None:
    # Raises UnknownTaskError naming close matches, or what makes the task untrainable
    # (info() checks what only resets and steps show); cached once good, so a task's
    # environment is built once per service.
    task = GymTask(env_id)
    try:
        task.info()
    finally:
        task.env.close()


def module_allowed(module: str, allowed: Sequence[str]) -> bool:
    """Whether ``module`` is one of ``allowed`` or inside one."""
    return any(module == name or module.startswith(name + ".") for name in allowed)


def guide_module_allowed(guide: str, allowed: Sequence[str]) -> bool:
    """Whether the module of ``package.module:name`` is one of ``allowed`` or inside one."""
    return module_allowed(guide.partition(":")[0], allowed)


def check_task_module(task: str, task_modules: Sequence[str]) -> None:
    """A task named by import path (``package.module:EnvId-v0``) is imported only from
    ``task_modules``."""
    module, _ = split_task_id(task)
    if module is not None and not module_allowed(module, task_modules):
        allowed = ", ".join(task_modules) or "none"
        raise Problem(
            422,
            f"task: '{task}' is not in a module this service imports tasks from (allowed: "
            f"{allowed}; the setting task_modules: start it with shepherd serve --task-module "
            "PACKAGE)",
        )


def check_runnable(
    cfg: TrainConfig, guide_modules: Sequence[str] = (), task_modules: Sequence[str] = ()
) -> None:
    """What ``shepherd train`` would refuse before training: an unknown task, a guide that
    does not resolve. Raised here, the job is never stored. A task or a guide named by
    import path is imported only from ``task_modules`` or ``guide_modules``: the import
    runs that module's code in the service, with the service's rights."""
    check_task_module(cfg.task, task_modules)
    try:
        _known_task(cfg.task)
    except UnknownTaskError as exc:
        raise Problem(422, f"task: {exc}") from None
    g = cfg.guidance
    # The imitated guide and the fallback pass the same allow-list: both are imported here.
    guides: list[tuple[str, str | None, Proficiency]] = []
    if method_of(cfg.method).needs_guide:
        guides.append(
            ("guidance.guide", g.guide, Proficiency(g.gain_scale, g.noise_std, g.random_prob))
        )
    if cfg.supervisor.enabled:
        setting = "supervisor.guide" if cfg.supervisor.guide else "guidance.guide"
        guides.append((setting, cfg.fallback_guide, Proficiency()))
    for setting, path, proficiency in guides:
        if path and not guide_module_allowed(path, guide_modules):
            allowed = ", ".join(guide_modules) or "none"
            raise Problem(
                422,
                f"{setting}: '{path}' is not in a module this service imports guides "
                f"from (allowed: {allowed}; start it with shepherd serve --guide-module PACKAGE)",
            )
        try:
            resolve_guide(cfg.task, path, proficiency)
        except GuideError as exc:
            raise Problem(422, f"{setting}: {exc}") from None
