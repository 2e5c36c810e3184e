"""The task registry: what Shepherd knows of a task beyond its gymnasium id.

A task family is the env id without its ``-vN`` version suffix (``FetchPush-v4`` is
``FetchPush``), the one key every lookup here uses. Each family has one ``TaskFamily``:
how its ids become known to gymnasium, its built-in guide, its unsafe predicates, and
the name of its symbolic model (a name only: the models live in ``supervisor.models``,
and nothing in ``controllers`` imports ``supervisor``). Adding a task is one entry in
``BUILTIN_TASKS``, or one ``register_task`` call from outside. A gymnasium id with no
entry still trains: with no built-in guide, no unsafe predicate beyond what its
environment reports, and no model.

A task may also be named by import path, as ``gymnasium.make`` takes it:
``my_tasks:ReachTarget-v0`` imports ``my_tasks`` (which registers ``ReachTarget-v0`` with
gymnasium, and may ``register_task`` its family) and then means ``ReachTarget-v0``. The
whole string is the task's id everywhere (configs, run directories, workers), so that
every process that makes the task imports the module first.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import threading
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cache
from types import MappingProxyType

import gymnasium as gym

from controllers import cartpole, fetch_guides, fetch_speed, safety
from controllers.protocols import GuideFn
from controllers.safety import UnsafeFn


class TaskModuleError(ImportError):
    """The module of a task named by import path cannot be imported."""


def split_task_id(env_id: str) -> tuple[str | None, str]:
    """``my_tasks:ReachTarget-v0`` to ``("my_tasks", "ReachTarget-v0")``; an id without a
    module to ``(None, env_id)``."""
    module, colon, name = env_id.partition(":")
    return (module, name) if colon else (None, env_id)


def gym_id(env_id: str) -> str:
    """The gymnasium id of a task id: without its module, if it names one."""
    return split_task_id(env_id)[1]


def import_task_module(env_id: str) -> None:
    """Import the module a task id names (a no-op for an id without one, or a module
    already imported); TaskModuleError in one line if it cannot be imported."""
    module, _ = split_task_id(env_id)
    if module is None:
        return
    if not module or not all(part.isidentifier() for part in module.split(".")):
        raise TaskModuleError(f"'{module}' is not a module name (package or package.module)")
    try:
        importlib.import_module(module)
    except Exception as exc:  # its own code runs here: any error is the module's
        raise TaskModuleError(
            f"cannot import task module '{module}': {type(exc).__name__}: {exc}"
        ) from None


def family_of(env_id: str) -> str:
    """``FetchPush-v4`` (or ``my_tasks:FetchPush-v4``) to ``FetchPush``: the key of every
    task lookup."""
    return gym_id(env_id).rsplit("-v", 1)[0]


@dataclass(frozen=True)
class TaskFamily:
    """Everything the rest of Shepherd asks about one task family."""

    family: str
    env_ids: tuple[str, ...]
    """The family's ids to name in messages and help; its registration may make more
    known (older versions), and every id of the family gets this entry."""
    register_envs: Callable[[], None]
    """Makes the family's ids known to gymnasium; run once, before the first is made."""
    guide: GuideFn | None = None
    """The built-in guide, used unless a run names its own."""
    guide_version: int = 1
    """Raised whenever the built-in guide's actions change. Past 1 it enters the guide's
    name (``FetchPush v2``), and with the name every cache key of what is fitted on the
    guide (Q^G, the RoA estimates, the guide's own check), so that none fitted on an
    earlier version is reused."""
    unsafe: Mapping[str, UnsafeFn] = field(default_factory=dict)
    """Unsafe predicates by name, beside what the environment reports itself in
    ``info["unsafe"]`` (CartPoleGoal does): a step is unsafe when either says so."""
    model: str | None = None
    """The name of the task's symbolic model in ``supervisor.models``, if it has one."""
    supervisor_estimator: str | None = None
    """The RoA estimator a supervised run uses when it names none: the best measured on
    this task. None: ``model`` for a task with a model, else ``risk``."""
    speed_up: Callable[[gym.Env], None] | None = None
    """Applied in place to every environment of the family once it is made, to step it
    faster; it must leave every observation, reward and state as they were, to the bit
    (the Fetch tasks resolve gymnasium-robotics' per-step name lookups once)."""

    def __post_init__(self) -> None:
        strays = [i for i in self.env_ids if family_of(i) != self.family]
        if self.guide_version < 1:
            raise ValueError(f"task family '{self.family}': guide_version must be 1 or more")
        if not self.env_ids or strays:
            raise ValueError(
                f"task family '{self.family}' needs env ids of its own family "
                f"(name-vN), got {', '.join(self.env_ids) or 'none'}"
            )
        object.__setattr__(self, "unsafe", MappingProxyType(dict(self.unsafe)))


@cache
def register_robotics() -> None:
    """Make the gymnasium-robotics ids (the Fetch tasks) known to gymnasium."""
    # gymnasium_robotics prints a notice about Adroit environments to stderr on import;
    # keep the terminal for what matters.
    with contextlib.redirect_stderr(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)


def _fetch_unsafe(workspace: safety.Workspace, *, moves_object: bool) -> dict[str, UnsafeFn]:
    """The Fetch predicates (``controllers.safety``). The object's two hold on the tasks
    with a table-top object only: FetchReach asks for goals below the table top, and
    pressing on the table is then what its task asks for (``safety.TABLE_MARGIN``)."""
    if not moves_object:
        return {"gripper outside its workspace": workspace.outside}
    return {
        "object off the table": safety.object_off_table,
        "gripper outside its workspace": workspace.outside,
        "gripper into the table": safety.gripper_into_table,
    }


BUILTIN_TASKS = (
    TaskFamily(
        "FetchReach",
        ("FetchReach-v4",),
        register_robotics,
        guide=fetch_guides.reach,
        unsafe=_fetch_unsafe(safety.REACH_WORKSPACE, moves_object=False),
        speed_up=fetch_speed.address_fetch_lookups,
    ),
    TaskFamily(
        "FetchPush",
        ("FetchPush-v4",),
        register_robotics,
        guide=fetch_guides.push,
        guide_version=2,
        unsafe=_fetch_unsafe(safety.PUSH_WORKSPACE, moves_object=True),
        supervisor_estimator="risk",
        speed_up=fetch_speed.address_fetch_lookups,
    ),
    TaskFamily(
        "FetchSlide",
        ("FetchSlide-v4",),
        register_robotics,
        guide=fetch_guides.slide,
        guide_version=2,
        unsafe=_fetch_unsafe(safety.SLIDE_WORKSPACE, moves_object=True),
        supervisor_estimator="risk",
        speed_up=fetch_speed.address_fetch_lookups,
    ),
    TaskFamily(
        "FetchPickAndPlace",
        ("FetchPickAndPlace-v4",),
        register_robotics,
        guide=fetch_guides.pick_and_place,
        guide_version=3,
        unsafe=_fetch_unsafe(safety.PICK_AND_PLACE_WORKSPACE, moves_object=True),
        supervisor_estimator="risk",
        speed_up=fetch_speed.address_fetch_lookups,
    ),
    # Its environment reports its own unsafe set (the pole down, the cart at the rail's end).
    TaskFamily(
        "CartPoleGoal",
        (cartpole.ENV_ID,),
        cartpole.register,
        guide=cartpole.lqr_guide,
        model="cartpole",
        supervisor_estimator="model",
    ),
)
"""Shepherd's own tasks; FetchReach moves no object and has neither the object's predicate
nor the table's."""

_TASKS: dict[str, TaskFamily] = {t.family: t for t in BUILTIN_TASKS}
_REGISTERED: set[str] = set()
"""Families whose ``register_envs`` has run in this process."""
_REGISTERING = threading.Lock()
"""The REST service checks tasks from several threads; each registration runs once."""


def register_task(entry: TaskFamily) -> None:
    """Add a task family; one that is already registered is refused."""
    with _REGISTERING:
        if entry.family in _TASKS:
            raise ValueError(f"task family '{entry.family}' is already registered")
        _TASKS[entry.family] = entry


def unregister_task(family: str) -> None:
    """Remove a family added by ``register_task`` (its gymnasium ids stay registered)."""
    with _REGISTERING:
        _TASKS.pop(family, None)
        _REGISTERED.discard(family)


def task_family(env_id: str) -> TaskFamily | None:
    """The registry entry of ``env_id``'s family; None for a task Shepherd has none for.
    A task named by import path is looked up once its module is imported (it may
    register its family)."""
    import_task_module(env_id)
    return _TASKS.get(family_of(env_id))


def task_families() -> tuple[TaskFamily, ...]:
    """Every registered family, by name."""
    return tuple(_TASKS[name] for name in sorted(_TASKS))


def _register_once(entry: TaskFamily) -> None:
    with _REGISTERING:
        if entry.family not in _REGISTERED:
            entry.register_envs()
            _REGISTERED.add(entry.family)


def make_known(env_id: str) -> None:
    """Import the module ``env_id`` names, if any (TaskModuleError); run the registration
    of its family; of every family when the id is still unknown after that, so that close
    matches can name every task."""
    entry = task_family(env_id)
    if entry is not None:
        _register_once(entry)
    if gym_id(env_id) not in gym.registry:
        for other in task_families():
            _register_once(other)


def default_estimator(env_id: str) -> str:
    """The estimator a supervised run of ``env_id`` uses when it names none (the entry's
    ``supervisor_estimator``). Looked up without importing a task module: a config is
    validated without running a module's code, so a task named by import path whose module
    is not imported yet counts as one without a model (``risk``)."""
    entry = _TASKS.get(family_of(env_id))
    if entry is None:
        return "risk"
    if entry.supervisor_estimator is not None:
        return entry.supervisor_estimator
    return "model" if entry.model is not None else "risk"


def unsafe_predicates(env_id: str) -> Mapping[str, UnsafeFn]:
    """The task's unsafe predicates by name; empty for a task with none registered."""
    entry = task_family(env_id)
    return MappingProxyType({}) if entry is None else entry.unsafe
