"""The guidance methods of Bøhn et al. (Sec. III-B): one registry, method name -> method.

    L_BC = sum_i ||a_G(s_i) - pi(s_i)||_2 * 1[reference_i > Q1(s_i, pi(s_i))]

added to the actor loss with a weight (paper: 2). The words, each for one thing:

- a *method* (``GuidanceMethod``, the config's ``method``): how a run is guided: its
  filter, how the BC weight changes over a run, and what else the run needs (a guide, Q^G);
- its *filter*: the indicator above, given by what it compares against (its reference;
  none means the indicator is 1); the *filter fraction* (metric ``qfilter_fraction``) is
  the share of a minibatch where it holds;
- an *ablation* (``Ablation``): a method with some of its settings set, which the paper's
  Fig. 2 sets beside it;
- a *variant*: a column of the experiment grid, a method or an ablation.

The methods:

- ``none``: plain TD3 + HER; no guide, no BC term.
- ``linear``: no reference (always imitate); the weight decays linearly to 0.
- ``naive`` (Nair et al. 2018): the learner's own ``Q1(s, a_G)``.
- ``qfilter`` (the paper): the guide's own fitted ``Q^G(s, a_G)``.
- ``qfilter-min``: the smaller of ``Q^G(s, a_G)`` and the learner's
  ``Q1(s, a_G)``: the guide is imitated only where both critics prefer its action, so
  the comparison with ``Q1(s, pi(s))`` is made by one estimator too.

Everything else (config validation, the learner, the experiment grid, the figures)
asks this registry; a new method is one ``register_method`` call. The tensor formulas
(the indicator, the BC loss) are in ``agent.td3``: this module imports no torch, so
a config can be validated where torch is not loaded (the service, simulator workers).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

    from agent.config import GuidanceConfig
    from agent.td3 import BCInputs

Reference = Callable[["BCInputs"], "torch.Tensor | None"]
"""A batch's reference values ``[B]``, or None for an indicator of 1 everywhere."""

WeightSchedule = Callable[["GuidanceConfig", int], float]
"""The BC weight at an env step, from the run's guidance settings."""


def no_reference(_inputs: BCInputs) -> None:
    """Always imitate: the indicator is 1."""
    return None


def learner_q1_reference(inputs: BCInputs) -> torch.Tensor:
    """``Q1(s, a_G)`` with the learner's own critic (Nair et al. 2018)."""
    return inputs.learner_q1(inputs.guide_action)


def guide_q_reference(inputs: BCInputs) -> torch.Tensor:
    """``Q^G(s, a_G)``, which the learner puts in the batch for a filter that needs Q^G."""
    if inputs.q_guide is None:
        raise ValueError("this method's filter needs the guide's Q-values")
    return inputs.q_guide


def guide_q_and_learner_reference(inputs: BCInputs) -> torch.Tensor:
    """``min(Q^G(s, a_G), Q1(s, a_G))``: the guide must be better by the learner's own critic
    as well as by Q^G. Q^G's side alone is an estimator of another bias (fitted on the
    guide's data against a static target policy, without target smoothing) than
    ``Q1(s, pi(s))``; with a slow guide it sits above the learner's values of both actions,
    so qfilter imitates where the learner's critic already rates its own action as high."""
    import torch

    return torch.minimum(guide_q_reference(inputs), inputs.learner_q1(inputs.guide_action))


def linear_bc_weight(base: float, env_steps: int, decay_steps: int) -> float:
    """``base`` at step 0, falling linearly to 0 at ``decay_steps`` (paper: 500k), then 0."""
    return base * max(0.0, 1.0 - env_steps / decay_steps)


def constant_weight(g: GuidanceConfig, _env_steps: int) -> float:
    return g.bc_weight


def linear_weight(g: GuidanceConfig, env_steps: int) -> float:
    return linear_bc_weight(g.bc_weight, env_steps, g.linear_decay_steps)


def zero_weight(_g: GuidanceConfig, _env_steps: int) -> float:
    return 0.0


@dataclass(frozen=True)
class Ablation:
    """An ablation of a method for the experiment grid: the method with some settings set."""

    name: str
    settings: Mapping[str, Any]
    """Dotted settings (``guidance.bc_term``) and their values."""
    color: str
    """Matplotlib colour of its curves."""


@dataclass(frozen=True)
class GuidanceMethod:
    """Everything the rest of the code asks about one guidance method."""

    name: str
    description: str
    """One line, for help strings: what the method imitates and when."""
    color: str
    """Matplotlib colour of its curves."""
    reference: Reference = no_reference
    weight: WeightSchedule = constant_weight
    needs_guide: bool = True
    needs_guide_q: bool = False
    """The reference reads ``Q^G(s, a_G)``: the run fits Q^G and batches carry its values."""
    init_critic_from_qg: bool = False
    """Default of ``guidance.init_critic_from_qg``: start the critics as copies of Q^G."""
    ablations: tuple[Ablation, ...] = ()
    """The paper's ablations of this method, for the experiment grid."""

    def bc_weight(self, g: GuidanceConfig, env_steps: int) -> float:
        """The BC term's weight after ``env_steps``; 0 where ``guidance.bc_term`` is off."""
        if not g.bc_term:
            return 0.0
        return self.weight(g, env_steps)


_METHODS: dict[str, GuidanceMethod] = {}


def register_method(guidance_method: GuidanceMethod) -> GuidanceMethod:
    """Add a method; its name must be new (and unlike any ablation's). Returns it."""
    taken = {a.name for f in _METHODS.values() for a in f.ablations} | set(_METHODS)
    clash = {guidance_method.name, *(a.name for a in guidance_method.ablations)} & taken
    if clash:
        raise ValueError(f"guidance method names already registered: {', '.join(sorted(clash))}")
    _METHODS[guidance_method.name] = guidance_method
    return guidance_method


def unregister_method(name: str) -> None:
    """Remove a method (a test's toy entry); unknown names raise KeyError."""
    del _METHODS[name]


def methods() -> tuple[GuidanceMethod, ...]:
    """Every registered method, in registration order."""
    return tuple(_METHODS.values())


GUIDED_DEFAULT_METHOD = "qfilter-min"
"""The method of a run that names a guide (``guidance.guide``) but no method: the one that
measured best across slow and fast guides (the README's "Slow guides" runs)."""


def method_names() -> tuple[str, ...]:
    return tuple(_METHODS)


def variant_names() -> tuple[str, ...]:
    """The experiment grid's variants: every method, then the ablations each declares."""
    return method_names() + tuple(a.name for f in _METHODS.values() for a in f.ablations)


def method_of(method: str) -> GuidanceMethod:
    """The registered method of that name; an unknown name raises ValueError naming the rest."""
    try:
        return _METHODS[method]
    except KeyError:
        raise ValueError(_unknown_method(method)) from None


def _unknown_method(method: str) -> str:
    known = [f"'{name}'" for name in _METHODS]
    choices = known[0] if len(known) == 1 else f"{', '.join(known[:-1])} or {known[-1]}"
    return f"Input should be {choices} (the registered guidance methods), not '{method}'"


def describe_methods() -> str:
    """The methods and what each imitates, for help strings."""
    return "; ".join(f"'{f.name}': {f.description}" for f in _METHODS.values())


register_method(
    GuidanceMethod(
        "none",
        "plain TD3 + HER, no guide",
        "tab:gray",
        weight=zero_weight,
        needs_guide=False,
    )
)
register_method(
    GuidanceMethod(
        "linear",
        "always imitates the guide, with a weight decaying linearly to 0",
        "tab:green",
        weight=linear_weight,
    )
)
register_method(
    GuidanceMethod(
        "naive",
        "imitates where the learner's Q1 prefers the guide's action (Nair et al. 2018)",
        "tab:orange",
        reference=learner_q1_reference,
        ablations=(Ablation("naive-qginit", {"guidance.init_critic_from_qg": True}, "tab:red"),),
    )
)
register_method(
    GuidanceMethod(
        "qfilter",
        "imitates where the guide's own fitted Q^G prefers its action (the paper)",
        "tab:blue",
        reference=guide_q_reference,
        needs_guide_q=True,
        init_critic_from_qg=True,
        ablations=(Ablation("qfilter-nobc", {"guidance.bc_term": False}, "tab:purple"),),
    )
)
register_method(
    GuidanceMethod(
        "qfilter-min",
        "imitates where both Q^G and the learner's Q1 prefer the guide's action",
        "tab:cyan",
        reference=guide_q_and_learner_reference,
        needs_guide_q=True,
        init_critic_from_qg=True,
    )
)
