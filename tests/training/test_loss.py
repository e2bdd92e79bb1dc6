"""The permutation-invariant pairwise loss."""
import math

import pytest
import torch

from usdfrac_training.loss import ALPHA, pairwise_loss


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def random_probs(n, k, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, k, generator=g, dtype=torch.float64).softmax(1)


def naive(probs, labels, alpha=ALPHA):
    n = len(labels)
    total = 0.0
    for i in range(n):
        for j in range(n):
            s = float(probs[i] @ probs[j])
            a = float(labels[i] == labels[j])
            total += -a * math.log(s) - (1 - a) * math.log(1 - s) + alpha * s
    return total / (n * n)


def test_matches_a_naive_double_loop():
    probs = random_probs(9, 4)
    labels = torch.tensor([0, 0, 1, 2, 2, 2, 1, 3, 0])
    assert abs(float(pairwise_loss(probs, labels)) - float(naive(probs, labels))) < 1e-9


def test_invariant_to_relabelling_the_ground_truth_and_permuting_the_slots():
    probs = random_probs(12, 5, seed=1)
    labels = torch.tensor([0, 1, 1, 2, 0, 3, 3, 3, 2, 1, 0, 4])
    base = pairwise_loss(probs, labels)
    relabelled = torch.tensor([7, 3, 9, 1, 2])[labels]
    assert torch.allclose(pairwise_loss(probs, relabelled), base)
    assert torch.allclose(pairwise_loss(probs[:, torch.randperm(5)], labels), base)


def test_gradients_finite_at_saturated_probabilities():
    for logits in (torch.tensor([[60.0, -60.0], [60.0, -60.0], [-60.0, 60.0]]),  # S -> 1 and S -> 0
                   torch.tensor([[60.0, -60.0], [-60.0, 60.0], [60.0, -60.0]]),
                   torch.tensor([[0.0, float("-inf")], [0.0, float("-inf")], [0.0, float("-inf")]])):
        logits.requires_grad_(True)
        loss = pairwise_loss(logits.softmax(1), torch.tensor([0, 1, 0]))
        loss.backward()
        assert torch.isfinite(loss) and torch.isfinite(logits.grad).all()


def test_overfits_one_small_example():
    torch.manual_seed(0)
    n, k = 24, 6
    x = torch.randn(n, 8)
    labels = torch.tensor([0] * 10 + [1] * 8 + [2] * 6)
    net = torch.nn.Sequential(torch.nn.Linear(8, 32), torch.nn.ReLU(), torch.nn.Linear(32, k))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    first = None
    for _ in range(300):
        loss = pairwise_loss(net(x).softmax(1), labels)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.3 * first
    assert len(set(net(x).argmax(1).tolist())) == 3
