"""Collection on a Fetch task: gymnasium-robotics' own lookups against Shepherd's by address.

The episode loop of training (``run_episode``, exploration noise on, a 400-300 actor of
seeded random weights, as ``bench/transport.py`` uses) on one ``GymTask`` per side:

- ``stock``: the environment as gymnasium-robotics makes it, every joint and site found
  by name on every step;
- ``address``: as ``GymTask`` makes it, the registry's ``speed_up``
  (``controllers.fetch_speed``): the same reads at addresses resolved once.

Both run the same episodes (the same reset seeds and noise), and first the observations
of both are checked to be equal to the bit. Each side times ``--episodes`` episodes with
``time.perf_counter`` (the process's CPU time beside it), the sides interleaved
``--repeats`` times; the medians are reported, with ``mj_step``'s own share timed inside
the same episodes: a step cannot cost less than its physics.

    python bench/fetch_step.py                       # FetchPush-v4, 40 episodes x 5
    python bench/fetch_step.py --task FetchPickAndPlace-v4

Its last lines are ``collection_vs_mj_step=X``, the CPU time of collection by address over
its ``mj_step`` time (the median repeat's), and ``address_vs_stock=X``: env steps/s by
address over stock.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np
from tqdm import tqdm
from transport import random_policy

from agent.config import ExplorationConfig
from agent.policy import PolicySnapshot
from controllers.tasks import GymTask, UnknownTaskError
from service.runs.collection import LocalCollector


def stock_task(env_id: str) -> GymTask:
    """A ``GymTask`` whose environment uses gymnasium-robotics' own methods again: the
    instance attributes ``speed_up`` set are removed, so the class's methods show."""
    task = GymTask(env_id)
    fetch = task.env.unwrapped
    for name in ("generate_mujoco_observations", "_step_callback", "_set_action"):
        vars(fetch).pop(name, None)
    return task


def collect(task: GymTask, actor: PolicySnapshot, episodes: range) -> tuple[int, list]:
    """Training's collection (``LocalCollector``, exploration noise on) of ``episodes``:
    env steps, and each episode's observations."""
    limit = task.info().max_episode_steps
    if limit is None:  # every Fetch task has one; the step budget below counts episodes by it
        raise SystemExit(f"{task.env_id} has no time limit: its episodes cannot be counted")
    steps = len(episodes) * limit
    done = LocalCollector(task, 0, ExplorationConfig()).collect(actor, episodes.start, steps)
    return sum(len(e.actions) for e in done), [e.obs for e in done]


class PhysicsClock:
    """Seconds spent in an environment's ``_mujoco_step`` (its ``n_substeps`` calls of
    ``mj_step``), timed inside the episodes being timed, so that both figures come from the
    same steps whatever else the machine is doing (a ``perf_counter`` pair a step: well
    under a microsecond)."""

    def __init__(self, task: GymTask) -> None:
        # gymnasium-robotics' MujocoRobotEnv, whose ``_mujoco_step`` ``Env`` does not declare
        fetch: Any = task.env.unwrapped
        stock_step = fetch._mujoco_step
        self.seconds = 0.0

        def timed(action: np.ndarray) -> None:
            start = time.perf_counter()
            stock_step(action)
            self.seconds += time.perf_counter() - start

        fetch._mujoco_step = timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="FetchPush-v4")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    try:
        sides = {"stock": stock_task(args.task), "address": GymTask(args.task)}
    except UnknownTaskError as exc:
        raise SystemExit(str(exc)) from None
    if "generate_mujoco_observations" not in vars(sides["address"].env.unwrapped):
        raise SystemExit(f"{args.task} is not a MuJoCo Fetch task: it has no lookups to time")
    shape = sides["address"].info().shape
    actor = random_policy(shape.obs_dim, shape.goal_dim, shape.act_dim)
    _, stock_obs = collect(sides["stock"], actor, range(3))
    _, fast_obs = collect(sides["address"], actor, range(3))
    if not all(np.array_equal(a, b) for a, b in zip(stock_obs, fast_obs, strict=True)):
        raise SystemExit("the observations by address differ from the stock ones")
    print("observations: identical to the bit over 3 episodes")

    rates: dict[str, list[float]] = {name: [] for name in sides}
    cpu: dict[str, list[float]] = {name: [] for name in sides}
    physics: dict[str, list[float]] = {name: [] for name in sides}
    clocks = {name: PhysicsClock(task) for name, task in sides.items()}
    with tqdm(total=args.repeats * len(sides), desc="timing", unit="side") as bar:
        for repeat in range(args.repeats):
            first = 3 + repeat * args.episodes
            for name, task in sides.items():
                clocks[name].seconds = 0.0
                wall, cpu0 = time.perf_counter(), time.process_time()
                steps, _ = collect(task, actor, range(first, first + args.episodes))
                rates[name].append(steps / (time.perf_counter() - wall))
                cpu[name].append(1000 * (time.process_time() - cpu0) / steps)
                physics[name].append(1000 * clocks[name].seconds / steps)
                bar.update()
    for name in sides:
        print(
            f"{name}: {statistics.median(rates[name]):.1f} env steps/s, "
            f"{statistics.median(cpu[name]):.3f} CPU ms a step, of which mj_step "
            f"{statistics.median(physics[name]):.3f} ms"
        )
    # Per repeat, over the same steps: what collection costs against its physics alone.
    over = [c / p for c, p in zip(cpu["address"], physics["address"], strict=True)]
    print(f"collection_vs_mj_step={statistics.median(over):.2f}")
    ratio = statistics.median(rates["address"]) / statistics.median(rates["stock"])
    print(f"address_vs_stock={ratio:.2f}")


if __name__ == "__main__":
    main()
