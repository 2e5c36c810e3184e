"""Guides: the controllers a user brings, behind the same ``act`` verb as the policy.

A guide is a pure, batched function ``(obs [B, o], goal [B, g]) -> actions [B, a]`` in
``[-1, 1]``: the same inputs always give the same actions, so its action can be
recomputed for any stored state under any relabelled goal. A task's built-in guide is
the one its entry in ``controllers.registry`` names; any other is named by import path,
``package.module:name``, where ``name`` is such a function (or an object with an ``act``
method of that signature).
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controllers.protocols import GuideFn
from controllers.registry import family_of, task_families, task_family


class GuideError(ValueError):
    """No guide for the task, or one that cannot be loaded or misbehaves."""


@dataclass(frozen=True)
class Proficiency:
    """Degrades a guide for proficiency studies while keeping it a pure function.

    Noise and random actions are drawn from a hash of the inputs, not from a generator,
    so a degraded guide still answers the same state and goal with the same action.
    """

    gain_scale: float = 1.0
    """Multiplies the guide's action (before clipping): below 1 is sluggish."""
    noise_std: float = 0.0
    """Std of Gaussian-like noise added to every action."""
    random_prob: float = 0.0
    """Probability that a state gets a uniformly random action instead."""

    def __post_init__(self) -> None:
        for name in ("gain_scale", "noise_std", "random_prob"):
            if getattr(self, name) < 0:
                raise GuideError(f"proficiency {name} must be >= 0")
        if self.random_prob > 1:
            raise GuideError("proficiency random_prob must be <= 1")

    @property
    def is_perfect(self) -> bool:
        return self.gain_scale == 1.0 and self.noise_std == 0.0 and self.random_prob == 0.0


def _input_hash(obs: np.ndarray, goal: np.ndarray, streams: int) -> np.ndarray:
    """Uniform numbers in [0, 1), ``[B, streams]``, determined by each row's inputs."""
    x = np.concatenate([obs, goal], axis=-1).astype(np.float64)
    proj = np.random.default_rng(12345).normal(size=(x.shape[1], streams)) * 1e3
    return np.modf(np.abs(np.sin(x @ proj + np.arange(streams)) * 43758.5453))[0]


@dataclass(frozen=True)
class Guide:
    """A named guide function, possibly degraded; an ``Actor``."""

    name: str
    fn: GuideFn
    proficiency: Proficiency = Proficiency()
    path: str | None = None
    """The import path it was loaded from (``package.module:name``); None for a task's
    built-in guide, which its task id names, and for one built in code."""

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        action = np.asarray(self.fn(obs, goal), np.float32)
        if action.ndim != 2 or len(action) != len(obs):
            raise GuideError(
                f"guide {self.name} returned shape {action.shape} for a batch of {len(obs)}"
            )
        p = self.proficiency
        if p.is_perfect:
            return action
        dims = action.shape[1]
        u = _input_hash(obs, goal, 3 * dims + 1)
        # Box-Muller on the hashed uniforms: noise that is Gaussian in distribution.
        noise = np.sqrt(-2 * np.log(np.maximum(u[:, :dims], 1e-12))) * np.cos(
            2 * np.pi * u[:, dims : 2 * dims]
        )
        degraded = np.clip(p.gain_scale * action + p.noise_std * noise, -1.0, 1.0)
        random = u[:, -1:] < p.random_prob
        uniform = 2 * u[:, 2 * dims : 3 * dims] - 1
        return np.where(random, uniform, degraded).astype(np.float32)


def load_by_path(path: str) -> GuideFn:
    """``package.module:name`` to the guide function it names."""
    module_name, sep, attr = path.partition(":")
    if not sep or not module_name or not attr:
        raise GuideError(f"guide '{path}' is not of the form package.module:name")
    # As uvicorn does for "module:app": a module in the working directory is found.
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise GuideError(f"cannot import guide module '{module_name}': {exc}") from None
    target: Any = module
    for part in attr.split("."):
        if not hasattr(target, part):
            raise GuideError(f"module '{module_name}' has no '{attr}'")
        target = getattr(target, part)
    if hasattr(target, "act") and callable(target.act):
        return target.act
    if not callable(target):
        raise GuideError(f"guide '{path}' is neither a function nor has an act method")
    return target


def builtin_guide_name(env_id: str) -> str:
    """``FetchPush-v4`` to ``FetchPush``: built-in guides are per task family (their
    names carry the guide's version past 1: ``resolve_guide``)."""
    return family_of(env_id)


def resolve_guide(
    env_id: str, spec: str | None = None, proficiency: Proficiency | None = None
) -> Guide:
    """The guide named by ``spec`` (an import path), or the task's built-in one."""
    proficiency = proficiency or Proficiency()
    if spec:
        return Guide(spec, load_by_path(spec), proficiency, path=spec)
    entry = task_family(env_id)
    if entry is None or entry.guide is None:
        known = ", ".join(t.family for t in task_families() if t.guide is not None)
        raise GuideError(
            f"no built-in guide for '{env_id}' (built-in: {known}); "
            "name one with --guide package.module:name"
        )
    name = entry.family if entry.guide_version == 1 else f"{entry.family} v{entry.guide_version}"
    return Guide(name, entry.guide, proficiency)


def identity(guide: Guide) -> dict[str, Any]:
    """What a fit on a guide's rollouts depends on, for cache keys: its name and
    proficiency, and for a guide named by import path the hash of its module's source, so
    that a mended guide is fitted anew (a built-in guide's name carries its version)."""
    out: dict[str, Any] = {"guide": guide.name, "proficiency": asdict(guide.proficiency)}
    if guide.path is not None:
        out["source"] = source_fingerprint(guide)
    return out


def import_path(guide: Guide, env_id: str) -> str | None:
    """How a simulator worker names ``guide`` to import it again: its import path, or None
    for the task's built-in guide (which the worker finds from the task id). GuideError,
    in one line, for a guide no import can find (a lambda, a closure, a function of
    ``__main__``): a worker in another process could not rebuild it."""
    if guide.path is not None:
        return guide.path
    entry = task_family(env_id)
    if entry is not None and entry.guide is not None and guide.fn is entry.guide:
        return None
    fn: Any = inspect.unwrap(guide.fn)
    module, qualname = getattr(fn, "__module__", None), getattr(fn, "__qualname__", "")
    if module and module != "__main__" and "<" not in qualname:
        path = f"{module}:{qualname}"
        try:
            if load_by_path(path) == guide.fn:
                return path
        except GuideError:
            pass
    where = f"{module}.{qualname}" if module else repr(guide.fn)
    raise GuideError(
        f"guide {guide.name} ({where}) cannot be sent to simulator workers: they import a "
        "guide by its path, and a lambda, a closure or a function of a script has none; "
        "define it at the top level of an importable module and name it as "
        "package.module:name"
    )


def source_fingerprint(guide: Guide) -> str | None:
    """A hash of the source of the module that defines the guide (None: no source)."""
    fn: Any = inspect.unwrap(guide.fn)
    owner = getattr(fn, "__self__", None)  # an object's bound ``act``
    try:
        path = inspect.getsourcefile(type(owner) if owner is not None else fn)
    except TypeError:
        return None
    if path is None or not Path(path).exists():
        return None
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]
