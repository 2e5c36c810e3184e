"""Actor and twin critics, built from sizes (a spec), never from an environment.

The networks' maths is written once, on plain tensors (``ActorWeights``,
``CriticWeights``), so that the TD3 update (``agent.td3``) can run it on the learner's
parameters, eagerly or inside a compiled graph; the modules evaluate the same functions
on their own parameters.
"""

from __future__ import annotations

import contextlib
import itertools
import math
from collections.abc import Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

Tensors = list[torch.Tensor]


def matmul_precision(bf16: bool) -> AbstractContextManager[None]:
    """bfloat16 autocast for the networks' matrix products where ``bf16``, else nothing."""
    if bf16:
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


@dataclass(frozen=True)
class ActorWeights:
    """The actor's maths on given parameters ``(W0, b0, W1, b1, ...)``, ``W`` as ``[out, in]``
    (``Actor.parameters()`` order)."""

    params: Sequence[torch.Tensor]
    bf16: bool = False
    """Matrix products in bfloat16; the output is float32 either way."""

    def pre_activation(self, x: torch.Tensor) -> torch.Tensor:
        """Output before tanh; the paper's L2 penalty acts on it."""
        last = len(self.params) // 2 - 1
        with matmul_precision(self.bf16):
            for i in range(last + 1):
                x = nn.functional.linear(x, self.params[2 * i], self.params[2 * i + 1])
                if i < last:
                    x = torch.relu(x)
        return x.float()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.pre_activation(x))


@dataclass(frozen=True)
class CriticWeights:
    """The twin critics' maths on given stacked weights: one ``baddbmm`` per layer
    computes every critic at once."""

    weights: tuple[torch.Tensor, ...]
    """``[n, in, out]`` per layer."""
    biases: tuple[torch.Tensor, ...]
    """``[n, 1, out]`` per layer."""
    bf16: bool = False
    """Matrix products in bfloat16; the values are float32 either way."""

    @classmethod
    def of(cls, params: Sequence[torch.Tensor], bf16: bool = False) -> CriticWeights:
        """From parameters in ``TwinCritic.parameters()`` order: the weights, then the biases."""
        half = len(params) // 2
        return cls(tuple(params[:half]), tuple(params[half:]), bf16)

    def detached(self) -> CriticWeights:
        """The same weights without autograd: gradients reach a critic's input only."""
        return CriticWeights(
            tuple(w.detach() for w in self.weights),
            tuple(b.detach() for b in self.biases),
            self.bf16,
        )

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``x [B, in]`` to ``[n, B]``: every critic's Q-value."""
        last = len(self.weights) - 1
        with matmul_precision(self.bf16):
            h = x.unsqueeze(0).expand(self.weights[0].shape[0], -1, -1)
            for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
                h = torch.baddbmm(b, h, w)
                if i < last:
                    h = torch.relu(h)
        return h.squeeze(-1).float()

    def q1(self, x: torch.Tensor) -> torch.Tensor:
        """``x [B, in]`` to ``[B]``: the first critic only, the one the actor maximises."""
        last = len(self.weights) - 1
        with matmul_precision(self.bf16):
            for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
                x = torch.addmm(b[0], x, w[0])
                if i < last:
                    x = torch.relu(x)
        return x.squeeze(-1).float()


class Actor(nn.Module):
    """Deterministic policy: MLP with ReLU hidden layers and a tanh output in ``[-1, 1]``."""

    def __init__(self, in_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        sizes = (in_dim, *hidden, act_dim)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(sizes))

    def pre_activation(self, x: torch.Tensor) -> torch.Tensor:
        """Output before tanh; the paper's L2 penalty acts on it."""
        return ActorWeights(list(self.parameters())).pre_activation(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.pre_activation(x))

    def numpy_weights(self) -> tuple[np.ndarray, ...]:
        """``(W0, b0, ...)`` with ``W`` as ``[in, out]``, for ``PolicySnapshot``."""
        out: list[np.ndarray] = []
        for layer in self.layers:
            assert isinstance(layer, nn.Linear)
            out.append(layer.weight.detach().T.contiguous().numpy().copy())
            out.append(layer.bias.detach().numpy().copy())
        return tuple(out)


INFERENCE_ROWS = 2048
"""Rows per block of ``TwinCritic.q1_inference``: 2048 x 400 floats (3.3 MB) stay in cache."""


class TwinCritic(nn.Module):
    """``n`` Q-networks held as stacked weights, evaluated together with batched matmuls.

    One ``baddbmm`` per layer computes both TD3 critics at once, which on a CPU is
    markedly faster than two separate MLPs. Initialisation matches ``nn.Linear``.
    """

    def __init__(self, in_dim: int, hidden: tuple[int, ...], n: int = 2) -> None:
        super().__init__()
        sizes = (in_dim, *hidden, 1)
        self.n = n
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            bound = 1.0 / math.sqrt(fan_in)
            weight = torch.empty(n, fan_in, fan_out).uniform_(-bound, bound)
            self.weights.append(nn.Parameter(weight))
            self.biases.append(nn.Parameter(torch.empty(n, 1, fan_out).uniform_(-bound, bound)))

    def view(self) -> CriticWeights:
        """The critics' maths on this module's parameters."""
        return CriticWeights(tuple(self.weights), tuple(self.biases))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x [B, in]`` to ``[n, B]``: every critic's Q-value."""
        return self.view()(x)

    def q1(self, x: torch.Tensor) -> torch.Tensor:
        """``x [B, in]`` to ``[B]``: the first critic only, the one the actor maximises."""
        return self.view().q1(x)

    @torch.no_grad()
    def q1_inference(self, x: torch.Tensor) -> torch.Tensor:
        """``q1`` without gradients over a large batch, ``INFERENCE_ROWS`` at a time, ReLU
        in place: the same values to the bit, in half the time at 100k rows.

        A round of qfilter asks Q^G for its 100k samples at once; whole, every hidden layer
        is a 100k x 400 array (160 MB) that misses every cache, and the pass runs at a third
        of the matmul peak. Blocks start at multiples of 2048 rows, and a last block of a
        single row joins the one before it: the matrix-vector product of the last layer
        rounds a lone row, and rows at other offsets, otherwise than a larger call does (7
        or 2041 rows differ from the same rows of a call of 8192; 2048 and 2049 do not).
        ``tests/agent/test_td3.py`` checks the sizes that matter.
        """
        n = x.shape[0]
        out = torch.empty(n, dtype=x.dtype)
        weights = [(w[0], b[0]) for w, b in zip(self.weights, self.biases, strict=True)]
        last = len(weights) - 1
        starts = list(range(0, n, INFERENCE_ROWS))
        if len(starts) > 1 and n - starts[-1] == 1:
            starts.pop()
        for start, stop in zip(starts, [*starts[1:], n], strict=True):
            h = x[start:stop]
            for i, (w, b) in enumerate(weights):
                h = torch.addmm(b, h, w)
                if i < last:
                    h.relu_()
            out[start:stop] = h.squeeze(-1)
        return out
