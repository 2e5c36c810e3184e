"""The episode loop: the one place that steps an environment.

It runs in-process for local collection and inside every simulator worker. It knows
environments only through the small ``ArrayEnv`` protocol of ``controllers.protocols``,
so ``agent/`` never imports gymnasium; ``controllers.tasks`` adapts a gymnasium task to it.
"""

from __future__ import annotations

import numpy as np

from agent.config import ExplorationConfig
from agent.episode import NAME_SEP, Episode
from controllers.protocols import Actor, ArrayEnv, Supervisor


def episode_seeds(run_seed: int, episode_id: int) -> tuple[int, np.random.Generator]:
    """The reset seed and the noise generator of a training episode.

    Both depend only on the run's seed and the episode's id, never on which process
    runs the episode or what ran before, so collection is reproducible and resumable
    and any worker can run any episode.
    """
    seq = np.random.SeedSequence([run_seed, episode_id])
    reset_seed, noise_seed = seq.generate_state(2)
    return int(reset_seed), np.random.default_rng(int(noise_seed))


def explore(action: np.ndarray, cfg: ExplorationConfig, rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise, clipped to the action box, and with probability ``random_eps``
    a uniformly random action instead."""
    noisy = np.clip(action + cfg.noise_std * rng.standard_normal(action.shape), -1.0, 1.0)
    if rng.random() < cfg.random_eps:
        noisy = rng.uniform(-1.0, 1.0, action.shape)
    return noisy.astype(np.float32)


def run_episode(
    env: ArrayEnv,
    actor: Actor,
    *,
    episode_id: int,
    reset_seed: int,
    policy_version: int = 0,
    exploration: ExplorationConfig | None = None,
    rng: np.random.Generator | None = None,
    supervisor: Supervisor | None = None,
) -> Episode:
    """Run one episode to its end; with ``exploration`` the behaviour policy adds noise.

    With a ``supervisor``, every action (noise included: exploration is what it guards
    against) is let through or replaced by the guide's, and the episode records the
    action applied and who applied it.
    """
    if exploration is not None and rng is None:
        raise ValueError("exploration needs a random generator")
    obs, ag, dg = env.reset(reset_seed)
    all_obs, all_ag, all_dg, actions, rewards = [obs], [ag], [], [], []
    guide_acted, takeover, margin, unsafe, unsafe_by = [], [], [], [], []
    if supervisor is not None:
        supervisor.reset()
        _lend_env(supervisor, env)
    while True:
        action = actor.act(obs[None], dg[None])[0]
        if exploration is not None and rng is not None:
            action = explore(action, exploration, rng)
        if supervisor is not None:
            decision = supervisor.decide(obs, dg, action)
            action = decision.action
            guide_acted.append(decision.guide_acted)
            takeover.append(decision.takeover)
            margin.append(decision.margin)
        step = env.step(action)
        unsafe.append(step.unsafe)
        unsafe_by.append([fired for _, fired in step.unsafe_by])
        all_dg.append(dg)
        actions.append(action)
        rewards.append(step.reward)
        obs, ag, dg = step.obs, step.achieved_goal, step.desired_goal
        all_obs.append(obs)
        all_ag.append(ag)
        if step.terminated or step.truncated:
            break
    return Episode(
        episode_id=episode_id,
        policy_version=policy_version,
        obs=np.asarray(all_obs, np.float32),
        achieved_goal=np.asarray(all_ag, np.float32),
        desired_goal=np.asarray(all_dg, np.float32),
        actions=np.asarray(actions, np.float32),
        rewards=np.asarray(rewards, np.float32),
        terminated=bool(step.terminated),
        success=float(step.success),
        guide_acted=np.asarray(guide_acted, bool),
        takeover=np.asarray(takeover, bool),
        margin=np.asarray(margin, np.float32),
        unsafe=np.asarray(unsafe, bool),
        unsafe_by=np.asarray(unsafe_by, bool).reshape(len(actions), len(step.unsafe_by)),
        unsafe_names=NAME_SEP.join(name for name, _ in step.unsafe_by),
    )


def _lend_env(supervisor: Supervisor, env: ArrayEnv) -> None:
    """An estimate that judges by looking ahead in the episode's own environment (the
    'simulator' estimator) is handed it before each episode; no other is touched."""
    use_env = getattr(getattr(supervisor, "estimate", None), "use_env", None)
    if use_env is not None:
        use_env(env)
