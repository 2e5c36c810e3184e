"""The TD3 pieces on hand-built numbers, and against an independent two-MLP reference."""

import copy

import pytest
import torch
from torch import nn

from agent.config import TD3Config
from agent.networks import Actor, TwinCritic
from agent.td3 import (
    AdamMoments,
    AdamSettings,
    TensorBatch,
    actor_loss,
    actor_steps,
    adam_,
    critic_loss,
    guide_q_target,
    polyak_update,
    smoothing_noise,
    td3_target,
)
from agent.td3_networks import TD3Networks


class ConstantActor(Actor):
    def __init__(self, value):
        super().__init__(1, 1, (1,))
        self.value = value

    def pre_activation(self, x):
        return torch.full((len(x), 1), self.value)

    def forward(self, x):
        return torch.full((len(x), 1), self.value)


class ActionCritic(TwinCritic):
    """Q1 = 10 a - 3, Q2 = 10 a - 1 (so min picks Q1), whatever the state."""

    def __init__(self):
        super().__init__(2, (1,))

    def forward(self, x):
        a = x[:, -1]
        return torch.stack([10 * a - 3, 10 * a - 1])


def batch(reward, terminated, n=2):
    return TensorBatch(
        x=torch.zeros(n, 1),
        action=torch.zeros(n, 1),
        reward=torch.tensor(reward),
        next_x=torch.zeros(n, 1),
        terminated=torch.tensor(terminated),
    )


def test_target_uses_the_smaller_critic_smoothed_action_and_termination():
    y = td3_target(
        ConstantActor(0.1),
        ActionCritic(),
        batch([-1.0, 0.0], [0.0, 1.0]),
        gamma=0.5,
        target_noise_clip=0.5,
        bounds=None,
        noise=torch.tensor([[0.3], [0.3]]),
    )
    # a' = 0.1 + 0.3 = 0.4; min(Q1, Q2) = 10 * 0.4 - 3 = 1; y = r + 0.5 * 1 * (1 - d)
    torch.testing.assert_close(y, torch.tensor([-0.5, 0.0]))


def test_target_noise_is_clipped_and_action_stays_in_range():
    y = td3_target(
        ConstantActor(0.9),
        ActionCritic(),
        batch([0.0, 0.0], [0.0, 0.0]),
        gamma=1.0,
        target_noise_clip=0.5,
        bounds=None,
        noise=torch.tensor([[-2.0], [2.0]]),
    )
    # -2 clipped to -0.5: a' = 0.4, Q = 1; +2 clipped to 0.5: a' = 1.4 -> 1.0, Q = 7.
    torch.testing.assert_close(y, torch.tensor([1.0, 7.0]))


def test_target_is_clipped_to_the_return_range():
    y = td3_target(
        ConstantActor(0.0),
        ActionCritic(),
        batch([-1.0, -1.0], [0.0, 0.0]),
        gamma=0.98,
        target_noise_clip=0.5,
        bounds=(-50.0, 0.0),
        noise=torch.tensor([[1.0], [-1.0]]),
    )
    # a' = 0.5 -> Q = 2, y = -1 + 1.96 = 0.96 -> 0; a' = -0.5 -> Q = -8, y = -8.84.
    torch.testing.assert_close(y, torch.tensor([0.0, -1.0 + 0.98 * -8.0]))
    far = td3_target(
        ConstantActor(-1.0),
        ActionCritic(),
        batch([-1.0, -1.0], [0.0, 0.0]),
        gamma=0.98,
        target_noise_clip=0.5,
        bounds=(-5.0, 0.0),
        noise=torch.zeros(2, 1),
    )
    torch.testing.assert_close(far, torch.tensor([-5.0, -5.0]))


def test_critic_loss_sums_each_critics_mse():
    critic = ActionCritic()
    b = TensorBatch(
        x=torch.zeros(2, 1),
        action=torch.tensor([[0.5], [0.0]]),
        reward=torch.zeros(2),
        next_x=torch.zeros(2, 1),
        terminated=torch.zeros(2),
    )
    loss, metrics = critic_loss(critic, b, torch.tensor([0.0, 0.0]))
    # Q1 = [2, -3], Q2 = [4, -1]: mse1 = (4 + 9)/2, mse2 = (16 + 1)/2
    assert loss.item() == pytest.approx(6.5 + 8.5)
    assert metrics["q_mean"].item() == pytest.approx(-0.5)


def test_actor_loss_is_minus_q1_plus_l2_on_pre_activations():
    torch.manual_seed(0)
    actor = Actor(3, 2, (8,))
    critic = TwinCritic(5, (8,))
    x = torch.randn(4, 3)
    loss, _ = actor_loss(actor, critic.view().detached(), x, action_l2=0.01)
    pre = actor.pre_activation(x)
    q1 = critic(torch.cat([x, torch.tanh(pre)], dim=-1))[0]
    expected = -q1.mean() + 0.01 * pre.pow(2).mean()
    torch.testing.assert_close(loss, expected)
    loss.backward()
    # Gradients reach the actor, not the critic.
    assert all(p.grad is not None for p in actor.parameters())
    assert all(p.grad is None for p in critic.parameters())


def two_mlps(critic: TwinCritic) -> list[nn.Sequential]:
    """An independent reference: the stacked critic as two ordinary MLPs."""
    nets = []
    for j in range(critic.n):
        layers: list[nn.Module] = []
        for w, b in zip(critic.weights, critic.biases, strict=True):
            lin = nn.Linear(w.shape[1], w.shape[2])
            with torch.no_grad():
                lin.weight.copy_(w[j].T)
                lin.bias.copy_(b[j, 0])
            layers += [lin, nn.ReLU()]
        nets.append(nn.Sequential(*layers[:-1]))
    return nets


def test_twin_critic_equals_two_separate_mlps():
    torch.manual_seed(1)
    critic = TwinCritic(6, (16, 8))
    x = torch.randn(5, 6)
    ref = two_mlps(critic)
    torch.testing.assert_close(critic(x), torch.stack([m(x).squeeze(-1) for m in ref]))
    torch.testing.assert_close(critic.q1(x), ref[0](x).squeeze(-1))


def test_q1_inference_in_blocks_is_q1_to_the_bit():
    torch.manual_seed(3)
    critic = TwinCritic(32, (400, 300))  # the paper's sizes, as Q^G has them
    # One block, a ragged last block, a last row that joins the block before it (alone
    # it rounds otherwise), and qfilter's round of 100k samples.
    for n in (1, 700, 5000, 2049, 4097, 100_000):
        x = torch.randn(n, 32)
        whole = critic.q1(x).detach()
        blocks = critic.q1_inference(x)
        assert torch.equal(blocks, whole), n
        assert blocks.requires_grad is False


def test_one_update_moves_critics_by_adam_first_step_and_delays_the_actor():
    torch.manual_seed(2)
    cfg = TD3Config(hidden=(16, 16), policy_delay=2, tau=0.1, critic_lr=1e-3, actor_lr=1e-3)
    learner = TD3Networks(cfg, in_dim=3, act_dim=2, target_bounds=(-50.0, 0.0))
    b = TensorBatch(
        x=torch.randn(10, 3),
        action=torch.rand(10, 2) * 2 - 1,
        reward=-torch.ones(10),
        next_x=torch.randn(10, 3),
        terminated=torch.zeros(10),
    )
    critic0 = copy.deepcopy(learner.critic)
    actor0 = copy.deepcopy(learner.actor)
    targets0 = copy.deepcopy(learner.critic_target)

    # Reference gradient of the critic loss, from two ordinary MLPs and the same target.
    torch.manual_seed(3)
    y = td3_target(
        learner.actor_target,
        learner.critic_target,
        b,
        smoothing_noise(1, b.action.shape, cfg.target_noise)[0],
        gamma=cfg.gamma,
        target_noise_clip=cfg.target_noise_clip,
        bounds=(-50.0, 0.0),
    )
    ref = two_mlps(critic0)
    inp = torch.cat([b.x, b.action], dim=-1)
    ref_loss = sum(((m(inp).squeeze(-1) - y) ** 2).mean() for m in ref)
    ref_loss.backward()

    torch.manual_seed(3)  # same target noise inside the update
    metrics = learner.update(b)
    assert metrics["critic_loss"].item() == pytest.approx(ref_loss.item(), rel=1e-5)
    # Adam's first step moves each weight by lr * g / (|g| + eps): about lr * sign(g).
    g = ref[0][0].weight.grad.T
    step = learner.critic.weights[0][0] - critic0.weights[0][0]
    expected = -cfg.critic_lr * g / (g.abs() + 1e-8)
    torch.testing.assert_close(step.detach(), expected, atol=1e-6, rtol=1e-3)
    # Policy delay 2: no actor or target change on the first update...
    for p, p0 in zip(learner.actor.parameters(), actor0.parameters(), strict=True):
        assert torch.equal(p, p0)
    for p, p0 in zip(learner.critic_target.parameters(), targets0.parameters(), strict=True):
        assert torch.equal(p, p0)
    # ...and on the second, the actor moves and targets take a polyak step of tau.
    metrics = learner.update(b)
    assert "actor_loss" in metrics
    assert any(
        not torch.equal(p, p0)
        for p, p0 in zip(learner.actor.parameters(), actor0.parameters(), strict=True)
    )
    for t, t0, p in zip(
        learner.critic_target.parameters(),
        targets0.parameters(),
        learner.critic.parameters(),
        strict=True,
    ):
        torch.testing.assert_close(t, 0.9 * t0 + 0.1 * p.detach())


def test_guide_q_target_bootstraps_at_the_given_next_input_with_the_smaller_critic():
    # The next input's last column is the guide's action a_G(s', g): 0.4 and 0.0.
    next_input = torch.tensor([[0.0, 0.4], [0.0, 0.0]])
    y = guide_q_target(
        ActionCritic(),
        next_input,
        reward=torch.tensor([-1.0, 0.0]),
        terminated=torch.tensor([0.0, 1.0]),
        gamma=0.5,
        bounds=None,
    )
    # min(Q1, Q2) = 10 * 0.4 - 3 = 1 and -3; y = r + 0.5 * (1 - d) * min Q: -0.5, 0 (terminal).
    torch.testing.assert_close(y, torch.tensor([-0.5, 0.0]))
    clipped = guide_q_target(
        ActionCritic(),
        torch.tensor([[0.0, 1.0], [0.0, -1.0]]),
        reward=torch.tensor([-1.0, -1.0]),
        terminated=torch.zeros(2),
        gamma=0.98,
        bounds=(-5.0, 0.0),
    )
    # Q = 7 -> y = -1 + 6.86 = 5.86 -> 0; Q = -13 -> y = -13.74 -> -5.
    torch.testing.assert_close(clipped, torch.tensor([0.0, -5.0]))


def test_polyak_update_moves_each_target_tau_of_the_way_to_its_online_tensor():
    targets = [torch.tensor([0.0, 10.0]), torch.tensor([[4.0]])]
    online = [torch.tensor([1.0, 0.0]), torch.tensor([[8.0]])]
    polyak_update(targets, online, 0.25)
    torch.testing.assert_close(targets[0], torch.tensor([0.25, 7.5]))
    torch.testing.assert_close(targets[1], torch.tensor([[5.0]]))
    torch.testing.assert_close(online[0], torch.tensor([1.0, 0.0]))  # the online side stays


def test_an_unknown_update_kind_is_refused_by_name():
    with pytest.raises(ValueError, match="td3_update must be 'eager' or 'compiled', not 'fast'"):
        TD3Networks(TD3Config(hidden=(4,)), in_dim=3, act_dim=2, target_bounds=None, update="fast")


def one_adam_step(opt: torch.optim.Adam) -> None:
    """``adam_`` on an optimiser's parameters, gradients and state."""
    params = [p for group in opt.param_groups for p in group["params"]]
    with torch.no_grad():
        adam_(params, [p.grad for p in params], AdamMoments.of(opt), AdamSettings.of(opt))


def test_adam_is_torchs_fused_adam_bit_for_bit():
    """Three steps each, the same gradients; the first creates the optimiser's state."""
    torch.manual_seed(4)
    nets = [TwinCritic(5, (7,)), None]
    nets[1] = copy.deepcopy(nets[0])
    opts = [torch.optim.Adam(n.parameters(), lr=1e-2, fused=True) for n in nets]
    x = torch.randn(9, 5)
    initial = nets[0].weights[0].detach().clone()
    for _ in range(3):
        for net, opt, step in zip(nets, opts, (lambda o: o.step(), one_adam_step), strict=True):
            opt.zero_grad(set_to_none=True)
            net(x).pow(2).sum().backward()
            step(opt)
    for p, q in zip(nets[0].parameters(), nets[1].parameters(), strict=True):
        assert torch.equal(p, q)
    for a, b in zip(opts[0].state.values(), opts[1].state.values(), strict=True):
        assert float(a["step"]) == float(b["step"]) == 3.0
        assert torch.equal(a["exp_avg"], b["exp_avg"]) and torch.equal(
            a["exp_avg_sq"], b["exp_avg_sq"]
        )
    assert not torch.equal(nets[1].weights[0], initial)  # adam_ did step


def test_adam_refuses_the_variants_it_does_not_implement():
    net = TwinCritic(3, (4,))
    with pytest.raises(ValueError, match="plain Adam only"):
        AdamSettings.of(torch.optim.Adam(net.parameters(), weight_decay=0.1))


def test_the_policy_delay_steps_the_actor_every_delay_th_update():
    assert actor_steps(0, 6, 2).tolist() == [False, True, False, True, False, True]
    assert actor_steps(1, 3, 2).tolist() == [True, False, True]
    assert actor_steps(4, 4, 3).tolist() == [False, True, False, False]


def test_smoothing_noise_is_drawn_step_by_step_as_one_step_at_a_time_would_be():
    torch.manual_seed(9)
    together = smoothing_noise(3, torch.Size([5, 3]), 0.2)
    torch.manual_seed(9)
    apart = [smoothing_noise(1, torch.Size([5, 3]), 0.2)[0] for _ in range(3)]
    assert torch.equal(together, torch.stack(apart))
    assert float(together.std()) == pytest.approx(0.2, rel=0.5)
