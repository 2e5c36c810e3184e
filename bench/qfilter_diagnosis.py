"""Why a Q-filtered run stays with a slow guide: three candidate causes, measured.

Loads a run directory's checkpoint (learner, normalisers, replay) and its ``guide_q.pt``,
samples minibatches from its buffer exactly as training does (HER relabelling, the
guide's action under the relabelled goal), and prints, on the same batches:

(a) bias: ``Q^G(s, a_G)`` against the learner's ``Q1(s, a_G)``, ``Q1(s, pi(s))`` (and
    ``min_j Qj``, the target critic's), with the share of samples each filter imitates:
    ``qfilter`` (``Q^G(s, a_G) > Q1(s, pi)``), ``naive`` (``Q1(s, a_G) > Q1(s, pi)``) and
    ``qfilter-min`` (``min(Q^G, Q1)(s, a_G) > Q1(s, pi)``), and the share of qfilter's
    imitated samples where the learner's own critic does not prefer the guide;
(b) scale: the norms of the gradients on the actor's parameters of TD3's term
    ``-mean Q1(s, pi(s))`` and of ``bc_weight * L_BC`` under the qfilter mask, and per
    sample, on the action, ``|dQ1/da| / B`` against the BC term's ``bc_weight``;
(c) exploration: how far the actor is from the guide, how the buffer's episodes did
    (share that reached the goal, per tenth of the buffer), and what the learner's critic
    and Q^G say of other actions (the run's guide at 2x and 4x its gain, which is faster
    only where the gain is what makes the guide slow: check with ``shepherd guide eval``;
    and, with ``--probe-run``, another run's actor, e.g. one that solved the task).

    python bench/qfilter_diagnosis.py RUN_DIR [--probe-run NONE_RUN_DIR] [--guide-q PATH]

``--guide-q`` takes Q^G from another run (for a run that fitted none, e.g. ``none``).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

import supervisor.estimators  # noqa: F401  (the built-in estimators' settings: a config needs them)
from agent.config import TrainConfig
from agent.guide_q import GuideQ
from agent.learner import Learner
from agent.run_dir import RunDirectory
from controllers.guides import Guide, Proficiency, resolve_guide
from controllers.protocols import TaskShape
from controllers.tasks import GymTask


def load_learner(run_dir: Path) -> tuple[TrainConfig, TaskShape, Learner, int]:
    """The run's learner as its checkpoint left it, and the env steps of that checkpoint."""
    run = RunDirectory.open(run_dir)
    cfg = run.load_config()
    shape = GymTask(cfg.task).info().shape
    # A learner without a guide or Q^G: the guide's actions and Q^G are computed here.
    learner = Learner(cfg.with_overrides({"method": "none"}), shape)
    state = run.load_checkpoint()
    if state is None:
        raise SystemExit(f"{run_dir} has no checkpoint")
    learner.load_state_dict(state["learner"])
    return cfg, shape, learner, int(state["counters"]["env_steps"])


def guide_of(cfg: TrainConfig, gain_factor: float = 1.0) -> Guide:
    """The run's guide, its gain scale multiplied by ``gain_factor``."""
    g = cfg.guidance
    scale = g.gain_scale * gain_factor
    return resolve_guide(cfg.task, g.guide, Proficiency(scale, g.noise_std, g.random_prob))


def q1(learner: Learner, x: torch.Tensor, a: torch.Tensor, target: bool = False) -> torch.Tensor:
    critic = learner.td3.critic_target if target else learner.td3.critic
    with torch.no_grad():
        return critic.q1(torch.cat([x, a], dim=-1))


def qmin(learner: Learner, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return learner.td3.critic(torch.cat([x, a], dim=-1)).min(dim=0).values


def grad_norm(loss: torch.Tensor, params: Sequence[torch.Tensor]) -> float:
    grads = torch.autograd.grad(loss, params, retain_graph=True)
    return float(torch.sqrt(torch.stack([(g**2).sum() for g in grads]).sum()))


def episode_success(learner: Learner) -> np.ndarray:
    """Per stored episode, in storage order: did its last step reach the goal."""
    buf = learner.buffer
    ends = np.flatnonzero(buf.valid & (np.arange(buf.capacity) + 1 == buf.episode_end))
    return (buf.reward[ends] == 0.0).astype(float)


def stats(name: str, v: torch.Tensor) -> str:
    return f"  {name:<34} mean {float(v.mean()):8.3f}   std {float(v.std()):7.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--guide-q", type=Path, help="Q^G's guide_q.pt (default: the run's own)")
    ap.add_argument("--probe-run", type=Path, help="a run whose actor is probed as 'faster'")
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    cfg, shape, learner, env_steps = load_learner(args.run_dir)
    guide = guide_of(cfg)
    qg_path = args.guide_q or args.run_dir / "guide_q.pt"
    guide_q = GuideQ.from_state_dict(torch.load(qg_path, weights_only=False), cfg, shape)
    rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)
    b = cfg.td3.batch_size
    raw = learner.buffer.sample(b, rng, n_batches=args.batches)
    obs = raw.obs.reshape(-1, raw.obs.shape[-1])
    goal = raw.goal.reshape(-1, raw.goal.shape[-1])
    tensors = learner.to_tensors(raw)
    x = tensors.x.reshape(len(obs), -1)
    next_x = tensors.next_x.reshape(len(obs), -1)
    a_g_np = guide.act(obs, goal)
    a_g = torch.from_numpy(a_g_np)
    with torch.no_grad():
        pi = learner.td3.actor(x)
    pi_np = pi.numpy().astype(np.float32)

    print(f"run {args.run_dir} ({cfg.method}, seed {cfg.seed}) at {env_steps} env steps; ")
    print(f"{args.batches} batches of {b} from its buffer, HER-relabelled as in training\n")

    print("(a) the filter's two sides and their estimators")
    qg_ag = guide_q.q(obs, goal, a_g_np)
    qg_pi = guide_q.q(obs, goal, pi_np)
    q1_ag, q1_pi = q1(learner, x, a_g), q1(learner, x, pi)
    rows = {
        "Q^G(s, a_G)      (qfilter's ref.)": qg_ag,
        "Q^G(s, pi(s))": qg_pi,
        "Q1(s, a_G)       (learner)": q1_ag,
        "Q1(s, pi(s))     (learner)": q1_pi,
        "min_j Qj(s, a_G) (learner)": qmin(learner, x, a_g),
        "min_j Qj(s, pi)  (learner)": qmin(learner, x, pi),
        "Q1'(s, pi(s))    (target critic)": q1(learner, x, pi, target=True),
    }
    for name, v in rows.items():
        print(stats(name, v))
    print(stats("Q^G(s, a_G) - Q1(s, a_G)", qg_ag - q1_ag))
    print(stats("Q1(s, a_G) - Q1(s, pi(s))", q1_ag - q1_pi))
    print(stats("|a_G - pi(s)|", (a_g - pi).norm(dim=-1)))
    # TD3's own pessimism, per bootstrap step: what the twin min and the target policy
    # smoothing take off the next state's value (Q^G's target has neither smoothing nor
    # a moving target policy).
    td3 = learner.td3
    with torch.no_grad():
        next_a = td3.actor_target(next_x)
        eps = (torch.randn_like(next_a) * td3.cfg.target_noise).clamp(
            -td3.cfg.target_noise_clip, td3.cfg.target_noise_clip
        )
        clean = td3.critic_target(torch.cat([next_x, next_a], dim=-1))
        noisy = td3.critic_target(torch.cat([next_x, (next_a + eps).clamp(-1, 1)], dim=-1))
    print(stats("per step: Q1'(s') - min_j Qj'(s')", clean[0] - clean.min(dim=0).values))
    print(stats("per step: smoothing, clean - noisy", clean.min(0).values - noisy.min(0).values))
    ref_min = torch.minimum(qg_ag, q1_ag)
    for name, ref in (("qfilter", qg_ag), ("naive", q1_ag), ("qfilter-min", ref_min)):
        print(f"  fraction imitated by {name:<12} {float((ref > q1_pi).float().mean()):.3f}")
    by_qg = qg_ag > q1_pi
    against = by_qg & (q1_ag <= q1_pi)
    print(
        f"  share of qfilter's imitated samples where the learner's own critic rates pi(s) "
        f"at least as high as a_G: {float(against.sum() / by_qg.sum().clamp(min=1)):.3f}"
    )

    print("\n(b) the scale of the BC term against TD3's actor term (qfilter's mask)")
    params = list(learner.td3.actor.parameters())
    q_norms, bc_norms, dq_da = [], [], []
    w = cfg.guidance.bc_weight
    for k in range(args.batches):
        xs, ag = x[k * b : (k + 1) * b], a_g[k * b : (k + 1) * b]
        mask = (qg_ag[k * b : (k + 1) * b] > q1_pi[k * b : (k + 1) * b]).float()
        act = learner.td3.actor(xs)
        q = learner.td3.critic.view().detached().q1(torch.cat([xs, act], dim=-1))
        q_norms.append(grad_norm(-q.mean(), params))
        bc = (torch.linalg.vector_norm(ag - act, dim=-1) * mask).sum()
        bc_norms.append(grad_norm(w * bc, params))
        a_leaf = act.detach().requires_grad_(True)
        qa = learner.td3.critic.q1(torch.cat([xs, a_leaf], dim=-1))
        (g,) = torch.autograd.grad(qa.sum(), a_leaf)
        dq_da.append(g.norm(dim=-1))
    dq = torch.cat(dq_da)
    print(f"  |grad_theta (-mean Q1)|            mean {np.mean(q_norms):10.4f}")
    print(f"  |grad_theta ({w:g} * L_BC)|           mean {np.mean(bc_norms):10.4f}")
    print(f"  ratio BC / Q                       {np.mean(bc_norms) / np.mean(q_norms):10.1f}")
    print(f"  per sample on the action: |dQ1/da| / B mean {float(dq.mean()) / b:.4f}")
    print(f"    (|dQ1/da| mean {float(dq.mean()):.3f}) against the BC term's {w:g} where imitated")

    print("\n(c) does the learner try, or know the value of, acting faster than the guide")
    succ = episode_success(learner)
    tenths = [f"{c.mean():.2f}" for c in np.array_split(succ, 10) if len(c)]
    print(f"  buffer episodes {len(succ)}, share ending at the goal per tenth: {' '.join(tenths)}")
    print(f"  |pi(s)| mean {float(pi.abs().mean()):.3f}   |a_G| mean {float(a_g.abs().mean()):.3f}")
    probes: list[tuple[str, np.ndarray]] = []
    for factor in (2.0, 4.0):
        probes.append((f"guide at gain x{factor:g}", guide_of(cfg, factor).act(obs, goal)))
    if args.probe_run is not None:
        _, _, other, other_steps = load_learner(args.probe_run)
        with torch.no_grad():
            other_pi = other.td3.actor(other.to_tensors(raw).x.reshape(len(obs), -1))
        probes.append((f"{args.probe_run.name} actor ({other_steps})", other_pi.numpy()))
    for name, a in probes:
        a = np.ascontiguousarray(a, np.float32)
        at = torch.from_numpy(a)
        d1 = q1(learner, x, at) - q1_ag
        dg = guide_q.q(obs, goal, a) - qg_ag
        print(
            f"  {name:<28} Q1(s,a)-Q1(s,a_G) {float(d1.mean()):7.3f}  "
            f"Q^G(s,a)-Q^G(s,a_G) {float(dg.mean()):7.3f}  |a-a_G| "
            f"{float((at - a_g).norm(dim=-1).mean()):.3f}"
        )


if __name__ == "__main__":
    main()
