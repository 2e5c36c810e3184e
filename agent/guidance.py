"""The behaviour-cloning term of Bøhn et al. (Sec. III-B) and its filters, as pure functions.

    L_BC = sum_i ||a_G(s_i) - pi(s_i)||_2 * 1[filter_i]        (summed over the batch)

added to the actor loss with weight ``bc_weight`` (paper: 2). Filters:

- ``always`` (method ``linear``): the indicator is 1; the weight decays linearly to 0.
- ``naive`` (Nair et al. 2018): ``Q1(s, a_G) > Q1(s, pi(s))`` with the learner's critic.
- ``qfilter`` (the paper): ``Q^G(s, a_G) > Q1(s, pi(s))`` with the guide's own Q-function.

Ties count as false: the guide must be strictly better to be imitated.
"""

from __future__ import annotations

from typing import Literal

import torch

Filter = Literal["always", "naive", "qfilter"]

FILTER_OF_METHOD: dict[str, Filter] = {"linear": "always", "naive": "naive", "qfilter": "qfilter"}


def bc_indicator(filter_: Filter, q_guide: torch.Tensor, q_actor: torch.Tensor) -> torch.Tensor:
    """``1[Q_guide(s, a_G) > Q1(s, pi(s))]`` as floats (all ones for ``always``)."""
    if filter_ == "always":
        return torch.ones_like(q_actor)
    return (q_guide > q_actor).to(q_actor.dtype)


def bc_loss(
    pi_action: torch.Tensor, guide_action: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """Sum over the batch of the L2 norm (not its square) of the action difference, masked."""
    return (torch.linalg.vector_norm(guide_action - pi_action, dim=-1) * mask).sum()


def linear_bc_weight(base: float, env_steps: int, decay_steps: int) -> float:
    """``base`` at step 0, falling linearly to 0 at ``decay_steps`` (paper: 500k), then 0."""
    return base * max(0.0, 1.0 - env_steps / decay_steps)
