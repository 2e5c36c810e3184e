"""Actor and twin critics, built from sizes (a spec), never from an environment."""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from torch import nn


class Actor(nn.Module):
    """Deterministic policy: MLP with ReLU hidden layers and a tanh output in ``[-1, 1]``."""

    def __init__(self, in_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        sizes = (in_dim, *hidden, act_dim)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(sizes))

    def pre_activation(self, x: torch.Tensor) -> torch.Tensor:
        """Output before tanh; the paper's L2 penalty acts on it."""
        for layer in self.layers[:-1]:
            x = torch.relu(layer(x))
        return self.layers[-1](x)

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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x [B, in]`` to ``[n, B]``: every critic's Q-value."""
        h = x.unsqueeze(0).expand(self.n, -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = torch.relu(h)
        return h.squeeze(-1)

    def q1(self, x: torch.Tensor, *, detach_weights: bool = False) -> torch.Tensor:
        """``x [B, in]`` to ``[B]``: the first critic only, the one the actor maximises.

        ``detach_weights`` lets gradients reach ``x`` (the actor's action) without
        computing gradients for the critic's own weights.
        """
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            w0, b0 = (w[0].detach(), b[0].detach()) if detach_weights else (w[0], b[0])
            x = torch.addmm(b0, x, w0)
            if i < last:
                x = torch.relu(x)
        return x.squeeze(-1)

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
