"""Inference without a gradient: the cached closed form and fused observable against the
gate-by-gate reference, their invalidation on every kind of parameter update, and the fusion
rule's choices."""

import math

import numpy as np
import pytest
import torch

from lqrl.config import Config
from lqrl.experiment import Experiment
from lqrl.quantum import VQC, CircuitSpec, circuit, fusion

F64 = torch.float64


def _reference(model: VQC, x: torch.Tensor) -> torch.Tensor:
    """The same circuit gate by gate, in double precision, from the module's weights now."""
    twin = VQC(
        n_qubits=model.spec.n_qubits,
        n_layers=model.spec.n_layers,
        entangler=model.spec.entangler,
        readout=model.spec.readout,
        encoding=model.spec.encoding,
        input_scale=model.input_scale.tolist(),
        encoding_scale=model.encoding_scale,
        fuse=False,
        dtype=torch.complex128,
    )
    with torch.no_grad():
        twin.weights.copy_(model.weights.detach().to(F64))
        return twin(x.to(F64))


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"n_qubits": 1, "n_layers": 3},
        {"n_qubits": 4, "n_layers": 2, "encoding": "rx", "entangler": "linear", "readout": 3},
        {"n_qubits": 5, "n_layers": 1, "readout": 2},
    ],
    ids=["paper", "1q", "4q-rx", "5q"],
)
@pytest.mark.parametrize("path", ["closed", "fused"])
def test_cached_inference_is_the_circuit(kwargs, path):
    model = VQC(
        dtype=torch.complex128,
        input_scale=0.7,
        encoding_scale=2.5,
        generator=torch.Generator().manual_seed(3),
        **kwargs,
    )
    n = model.n_qubits
    for batch in ((), (1,), (7, 3)):
        x = torch.randn(*batch, n, generator=torch.Generator().manual_seed(4), dtype=F64) * 2
        with torch.no_grad():
            got = model._infer(x, model.weights, path)
        assert got.shape == batch
        torch.testing.assert_close(got, _reference(model, x), rtol=0, atol=1e-12)


def test_a_forward_without_gradient_takes_the_cache_and_one_with_does_not():
    model = VQC(generator=torch.Generator().manual_seed(0))
    x = torch.randn(5, 3, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        z = model(x)
    cached = model._inference
    assert cached is not None and model.evaluator(5, inference=True) == "closed"
    with torch.no_grad():
        model(x)
    assert model._inference is cached  # weights unchanged: not rebuilt
    with_grad = model(x)
    assert with_grad.requires_grad
    torch.testing.assert_close(z, with_grad.detach(), rtol=0, atol=1e-6)
    torch.testing.assert_close(z.double(), _reference(model, x), rtol=0, atol=1e-6)


def _updates():
    """Ways a weight changes, each applied to a module in place (name, fn(model))."""

    def optimiser(model):
        opt = torch.optim.Adam(model.parameters(), lr=0.1)
        model(torch.ones(2, 3)).sum().backward()
        opt.step()

    def load_state_dict(model):
        other = VQC(generator=torch.Generator().manual_seed(9))
        model.load_state_dict(other.state_dict())

    def in_place(model):
        with torch.no_grad():
            model.weights.add_(0.3)

    def data(model):
        model.weights.data = model.weights.data + 0.3

    def through_numpy(model):
        view = model.weights.detach().numpy()
        np.add(view, 0.3, out=view)

    def double(model):
        model.double()

    return [
        ("optimiser", optimiser),
        ("load_state_dict", load_state_dict),
        ("in_place", in_place),
        ("data", data),
        ("numpy", through_numpy),
        ("double", double),
    ]


@pytest.mark.parametrize(("name", "update"), _updates(), ids=[n for n, _ in _updates()])
def test_any_parameter_update_invalidates_the_cache(name, update):
    model = VQC(generator=torch.Generator().manual_seed(0))
    x = torch.randn(4, 3, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        before = model(x)
        model._infer(x, model.weights, "fused")  # both caches filled
    update(model)
    for path in ("closed", "fused"):
        with torch.no_grad():
            after = model._infer(x, model.weights, path)
        reference = _reference(model, x)
        if name == "double":  # the same values, now in double precision
            assert after.dtype == F64
            torch.testing.assert_close(after, reference, rtol=0, atol=1e-12)
        else:
            assert float((reference - before.double()).abs().max()) > 1e-3, name
            torch.testing.assert_close(after.double(), reference, rtol=0, atol=2e-6)


def test_set_theta_reaches_the_policys_inference():
    policy = Experiment(Config()).policy(generator=torch.Generator().manual_seed(0))
    x = torch.tensor([[1.0, -0.5, 20.0], [-3.0, 2.0, 25.0]])
    with torch.no_grad():
        before = policy(x)
        policy.set_theta(policy.theta() + 0.2)
        after = policy(x)
        policy.vqc.fuse = False
        reference = policy(x)
    assert float((after - before).abs().max()) > 1e-3
    torch.testing.assert_close(after, reference, rtol=0, atol=1e-5)


def test_the_fusion_rule_is_a_rule_of_measured_costs():
    # Every evaluator's modelled time grows with the batch and the qubits.
    for path in fusion.EVALUATORS:
        times = [fusion.predicted(path, n, 2, 64, True) for n in range(1, 11)]
        assert times == sorted(times) and times[0] > 0
        assert fusion.predicted(path, 3, 2, 4096, True) > fusion.predicted(path, 3, 2, 1, True)
    # The fused observable is 4^n entries: never built past FUSE_MAX_QUBITS.
    assert fusion.choose(fusion.FUSE_MAX_QUBITS + 1, 1, 1, inference=False) == "gates"
    assert not VQC(n_qubits=20, n_layers=1, entangler="none").uses_fused
    assert not VQC(reupload=True).uses_fused and not VQC(fuse=False).uses_fused
    # The paper's circuit and the 6 qubits fuse at a training batch.
    assert VQC().uses_fused and VQC(n_qubits=6).uses_fused
    assert fusion.choose(3, 2, 1, inference=True) == "closed"


def test_the_cache_is_not_the_modules_state():
    model = VQC(generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        model(torch.zeros(1, 3))
    assert set(model.state_dict()) == {"input_scale", "weights"}
    assert math.isclose(model.encoding_scale, model._inference.encoding_scale)


def test_rows_of_weights_bypass_the_cache():
    """functional_call's batched weights (rows of theta) are not the module's own."""
    model = VQC(dtype=torch.complex128, generator=torch.Generator().manual_seed(0))
    rows = model.weights.detach() + 0.1 * torch.randn(4, 1, *model.spec.weight_shape, dtype=F64)
    x = torch.randn(4, 6, 3, dtype=F64)
    with torch.no_grad():
        got = torch.func.functional_call(model, {"weights": rows}, (x,))
    ref = circuit.expval_gates(CircuitSpec(), model.encode(x), rows)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)
    assert model._inference is None
