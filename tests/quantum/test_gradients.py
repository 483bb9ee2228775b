"""The three differentiation methods against each other, finite differences and gradcheck."""

import pytest
import torch

from lqrl.quantum import VQC, CircuitSpec, circuit, finite_diff, parameter_shift

F64 = torch.float64


def _grads(model, x):
    x = x.clone().requires_grad_()
    model.zero_grad()
    out = model(x)
    # A non-uniform cotangent, so each output's gradient is weighted differently.
    (out * torch.linspace(-1, 2, out.numel(), dtype=F64).reshape(out.shape)).sum().backward()
    return out.detach(), model.weights.grad.clone(), x.grad.clone()


def _model(diff_method, seed=0, **kwargs):
    return VQC(
        dtype=torch.complex128,
        diff_method=diff_method,
        generator=torch.Generator().manual_seed(seed),
        **kwargs,
    )


CASES = [
    {"fuse": True},
    {"fuse": False},
    {"reupload": True},
    {"n_qubits": 4, "n_layers": 3, "encoding": "rx", "readout": 2, "entangler": "linear"},
]


@pytest.mark.parametrize("kwargs", CASES, ids=["fused", "gates", "reupload", "4q-rx"])
def test_parameter_shift_equals_backprop(kwargs):
    n = kwargs.get("n_qubits", 3)
    x = torch.randn(6, n, generator=torch.Generator().manual_seed(1), dtype=F64) * 2
    ref = _grads(_model("autograd", **kwargs), x)
    got = _grads(_model("param-shift", **kwargs), x)
    for a, b in zip(ref, got, strict=True):
        torch.testing.assert_close(b, a, rtol=0, atol=1e-9)
    assert ref[1].abs().max() > 1e-2 and ref[2].abs().max() > 1e-2  # a gradient worth comparing


@pytest.mark.parametrize("kwargs", CASES[:3], ids=["fused", "gates", "reupload"])
def test_finite_diff_equals_backprop(kwargs):
    x = torch.randn(6, 3, generator=torch.Generator().manual_seed(2), dtype=F64) * 2
    ref = _grads(_model("autograd", **kwargs), x)
    got = _grads(_model("finite-diff", **kwargs), x)
    for a, b in zip(ref, got, strict=True):
        torch.testing.assert_close(b, a, rtol=0, atol=1e-5)


def test_backprop_matches_numerical_derivative():
    model = _model("autograd", seed=3)
    x = torch.randn(4, 3, generator=torch.Generator().manual_seed(4), dtype=F64)
    _, grad_w, _ = _grads(model, x)
    weight = torch.linspace(-1, 2, 4, dtype=F64)
    h = 1e-6
    flat = model.weights.detach().reshape(-1).clone()
    for k in range(flat.numel()):
        with torch.no_grad():
            plus, minus = flat.clone(), flat.clone()
            plus[k] += h
            minus[k] -= h
            model.weights.copy_(plus.reshape(model.weights.shape))
            fp = (model(x) * weight).sum()
            model.weights.copy_(minus.reshape(model.weights.shape))
            fm = (model(x) * weight).sum()
            model.weights.copy_(flat.reshape(model.weights.shape))
        assert abs((fp - fm).item() / (2 * h) - grad_w.reshape(-1)[k].item()) < 1e-7


@pytest.mark.parametrize("fused", [True, False])
def test_gradcheck_on_both_functions(fused):
    spec = CircuitSpec()
    evaluate = (
        (lambda p, w: circuit.expval_fused(spec, p, w))
        if fused
        else (lambda p, w: circuit.expval_gates(spec, p, w))
    )
    g = torch.Generator().manual_seed(5)
    phi = (torch.rand(3, 1, 3, generator=g, dtype=F64) * 4 - 2).requires_grad_()
    w = (torch.rand(2, 3, 3, generator=g, dtype=F64) * 4 - 2).requires_grad_()
    assert torch.autograd.gradcheck(lambda p, q: parameter_shift(evaluate, p, q), (phi, w))
    assert torch.autograd.gradcheck(
        lambda p, q: finite_diff(evaluate, p, q, 1e-6), (phi, w), atol=1e-5
    )


def test_batched_weights_get_their_own_gradients():
    spec = CircuitSpec()
    g = torch.Generator().manual_seed(6)
    phi = torch.rand(5, 1, 3, generator=g, dtype=F64)
    w = torch.rand(4, 1, 2, 3, 3, generator=g, dtype=F64)

    def grads(fn):
        wq = w.clone().requires_grad_()
        fn(phi, wq).sum().backward()
        return wq.grad

    ref = grads(lambda p, q: circuit.expval_fused(spec, p, q))
    got = grads(lambda p, q: parameter_shift(lambda a, b: circuit.expval_fused(spec, a, b), p, q))
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)


def test_shift_gradients_flow_through_a_recurrence():
    """A rollout-like graph: each step's input depends on the previous step's output."""

    def unroll(model):
        x = torch.tensor([[0.5, -0.2, 1.0]], dtype=F64, requires_grad=True)
        state, total = x, 0.0
        for _ in range(5):
            z = model(state)
            state = state + 0.3 * torch.stack((z, -z, z**2), -1)
            total = total + (state**2).sum()
        model.zero_grad()
        total.backward()
        return model.weights.grad.clone(), x.grad.clone()

    ref = unroll(_model("autograd", seed=8))
    for method in ("param-shift", "finite-diff"):
        got = unroll(_model(method, seed=8))
        tol = 1e-9 if method == "param-shift" else 1e-5
        for a, b in zip(ref, got, strict=True):
            torch.testing.assert_close(b, a, rtol=0, atol=tol)


def test_single_precision_gradients_are_close():
    x = torch.randn(8, 3, generator=torch.Generator().manual_seed(9))
    grads = {}
    for method in ("autograd", "param-shift", "finite-diff"):
        model = VQC(diff_method=method, generator=torch.Generator().manual_seed(0))
        xx = x.clone().requires_grad_()
        model(xx).sum().backward()
        grads[method] = model.weights.grad
    torch.testing.assert_close(grads["param-shift"], grads["autograd"], rtol=0, atol=1e-5)
    torch.testing.assert_close(grads["finite-diff"], grads["autograd"], rtol=0, atol=1e-3)
