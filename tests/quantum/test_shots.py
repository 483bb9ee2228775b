"""Finite shots (`lqrl.quantum.shots`): estimates against the binomial they must follow, the
exact limit, seeded reproducibility, parameter-shift under a shot budget, and shot counting.
Every tolerance is a multiple of the binomial standard error, never a fixed number."""

import math

import pytest
import torch

from lqrl.quantum import VQC, DiffMethod, NoiseModel
from lqrl.quantum.shots import Shots, check_shots, estimate_expval, standard_error

Z = torch.tensor([-1.0, -0.9, -0.3, 0.0, 0.25, 0.8, 1.0], dtype=torch.float64)


def test_estimates_are_unbiased_with_the_binomial_spread() -> None:
    shots, reps = 400, 20_000
    gen = torch.Generator().manual_seed(0)
    est = estimate_expval(Z.expand(reps, -1), shots, gen)
    counts = est * shots  # n0 - n1, which has the parity of N
    assert float((counts - counts.round()).abs().max()) < 1e-9
    assert bool((counts.round() % 2 == shots % 2).all())
    sd = standard_error(Z, shots)
    # The mean of reps estimates is within 5 standard errors of the mean of <Z>.
    assert bool(((est.mean(0) - Z).abs() <= 5 * sd / math.sqrt(reps) + 1e-12).all())
    # The sample variance of a binomial: relative spread sqrt(2 / reps) at this many reps.
    inner = sd > 0
    ratio = est.std(0)[inner] / sd[inner]
    assert bool(((ratio - 1).abs() <= 5 * math.sqrt(2 / reps)).all())
    assert torch.equal(est[:, 0], -torch.ones(reps, dtype=torch.float64))  # <Z> = -1 is exact
    assert torch.equal(est[:, -1], torch.ones(reps, dtype=torch.float64))


def test_many_shots_reproduce_the_exact_circuit() -> None:
    model = VQC(3, 2, dtype=torch.complex128, generator=torch.Generator().manual_seed(1))
    x = torch.randn(64, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        exact = model(x)
        for shots in (10**4, 10**8):
            model.shots = Shots(shots, torch.Generator().manual_seed(3))
            est = model(x)
            bound = 5 * standard_error(exact, shots) + 1e-12
            assert bool(((est - exact).abs() <= bound).all())


def test_the_same_seed_draws_the_same_shots() -> None:
    def draw(seed: int) -> torch.Tensor:
        model = VQC(3, 2, generator=torch.Generator().manual_seed(1))
        model.shots = Shots(100, torch.Generator().manual_seed(seed))
        with torch.no_grad():
            return model(torch.zeros(8, 3))

    assert torch.equal(draw(4), draw(4))
    assert not torch.equal(draw(4), draw(5))


def test_shots_follow_the_noisy_circuit_readout_error_included() -> None:
    noise = NoiseModel(depolarizing=0.02, readout=0.05)
    exact = VQC(3, 2, noise=noise, dtype=torch.complex128)
    sampled = VQC(3, 2, noise=noise, shots=2000, dtype=torch.complex128)
    sampled.load_state_dict(exact.state_dict())
    sampled.shots.generator = torch.Generator().manual_seed(7)
    x = torch.randn(16, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(8))
    reps = 200
    with torch.no_grad():
        truth = exact(x)
        mean = torch.stack([sampled(x) for _ in range(reps)]).mean(0)
    bound = 5 * standard_error(truth, 2000) / math.sqrt(reps) + 1e-12
    assert bool(((mean - truth).abs() <= bound).all())


def test_parameter_shift_under_shots_estimates_the_exact_gradient() -> None:
    """Each entry is (f+ - f-) / 2 of two N-shot estimates: standard error at most
    sqrt(2 / N) / 2, for every weight and encoding angle."""
    shots = 10**6
    kw = {"diff_method": DiffMethod.PARAM_SHIFT, "dtype": torch.complex128}
    exact = VQC(3, 2, generator=torch.Generator().manual_seed(9), **kw)
    sampled = VQC(3, 2, shots=shots, **kw)
    sampled.load_state_dict(exact.state_dict())
    sampled.shots.generator = torch.Generator().manual_seed(10)
    x = torch.tensor([[0.3, -0.7, 1.1]], dtype=torch.float64)
    grads = []
    for model in (exact, sampled):
        xi = x.clone().requires_grad_(True)
        model(xi).sum().backward()
        grads.append((model.weights.grad.clone(), xi.grad.clone()))
    bound = 5 * math.sqrt(2 / shots) / 2
    assert float((grads[1][0] - grads[0][0]).abs().max()) <= bound
    # The inputs' gradient runs through the encoding's chain rule, |d phi / d x| <= pi.
    assert float((grads[1][1] - grads[0][1]).abs().max()) <= math.pi * bound
    assert float(grads[0][0].abs().max()) > 10 * bound  # a gradient that could be missed


def test_shots_spent_count_every_estimated_circuit() -> None:
    n, batch = 50, 4
    model = VQC(3, 2, diff_method=DiffMethod.PARAM_SHIFT, shots=n)
    x = torch.zeros(batch, 3, requires_grad=True)
    out = model(x)
    assert model.shots.spent == n * batch
    out.sum().backward()
    # 2 shifted circuits per trainable angle (2 x 3 x 3) and per encoding angle (3).
    assert model.shots.spent == n * batch * (1 + 2 * (18 + 3))


def test_autograd_cannot_differentiate_shots() -> None:
    model = VQC(3, 2, shots=10)
    with pytest.raises(ValueError, match="autograd cannot differentiate a sampled"):
        model(torch.zeros(2, 3))
    with torch.no_grad():
        assert model(torch.zeros(2, 3)).shape == (2,)


@pytest.mark.parametrize("shots", [0, -3, 2.5, True, 10**10])
def test_bad_shot_counts_are_refused(shots) -> None:
    with pytest.raises(ValueError, match=r"shots must be an integer in \[1"):
        check_shots(shots)
