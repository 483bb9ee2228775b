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


@pytest.mark.parametrize(
    ("phi_shape", "w_shape"),
    [((5, 1), ()), ((4, 5, 1), (4, 1)), ((6, 1), (6,)), ((1,), (3,))],
    ids=["one-weights", "rows", "weights-per-input", "inputs-broadcast"],
)
@pytest.mark.parametrize("encoding", ["ry", "rx"])
def test_factored_shifts_equal_backprop_for_every_batch_layout(phi_shape, w_shape, encoding):
    """The fused evaluator's shifted observables and states (`gradients.Factored`) against
    autograd through it, for the batch layouts rows of theta and broadcasting produce."""
    spec = CircuitSpec(encoding=encoding)
    g = torch.Generator().manual_seed(11)
    phi = torch.rand(*phi_shape, 3, generator=g, dtype=F64) * 6 - 3
    w = torch.rand(*w_shape, 2, 3, 3, generator=g, dtype=F64) * 6 - 3
    fused = circuit.Fused(spec)

    def grads(fn):
        p, q = phi.clone().requires_grad_(), w.clone().requires_grad_()
        out = fn(p, q)
        cotangent = torch.linspace(-1, 2, out.numel(), dtype=F64).reshape(out.shape)
        return (out, *torch.autograd.grad((out * cotangent).sum(), [p, q]))

    ref = grads(fused)
    for fn, tol in ((parameter_shift, 1e-12), (lambda e, p, q: finite_diff(e, p, q, 1e-6), 1e-6)):
        got = grads(lambda p, q, fn=fn: fn(fused, p, q))
        for a, b in zip(ref, got, strict=True):
            assert a.shape == b.shape
            torch.testing.assert_close(b, a, rtol=0, atol=tol)


def test_gradcheck_on_the_factored_functions():
    fused = circuit.Fused(CircuitSpec(n_qubits=2, n_layers=2))
    g = torch.Generator().manual_seed(12)
    phi = (torch.rand(3, 1, 2, generator=g, dtype=F64) * 4 - 2).requires_grad_()
    w = (torch.rand(2, 2, 3, generator=g, dtype=F64) * 4 - 2).requires_grad_()
    assert torch.autograd.gradcheck(lambda p, q: parameter_shift(fused, p, q), (phi, w))
    assert torch.autograd.gradcheck(
        lambda p, q: finite_diff(fused, p, q, 1e-6), (phi, w), atol=1e-5
    )


def test_a_graph_walked_twice_shifts_once(monkeypatch):
    """The input slope and then the weights' share (a rollout's adjoint) reuse one set of
    shifted evaluations, and both walks give autograd's numbers."""
    from lqrl.quantum import gradients

    fused = circuit.Fused(CircuitSpec())
    calls = []
    real = gradients._Shifts.differences

    def counting(self, *args):
        calls.append(self.d_w is None and self.d_observable is None)
        return real(self, *args)

    monkeypatch.setattr(gradients._Shifts, "differences", counting)
    g = torch.Generator().manual_seed(13)
    phi = (torch.rand(4, 1, 3, generator=g, dtype=F64) * 4 - 2).requires_grad_()
    w = (torch.rand(2, 3, 3, generator=g, dtype=F64) * 4 - 2).requires_grad_()
    out = parameter_shift(fused, phi, w).sum()
    (d_phi,) = torch.autograd.grad(out, [phi], retain_graph=True)
    (d_w,) = torch.autograd.grad(out, [w])
    ref_phi, ref_w = torch.autograd.grad(fused(phi, w).sum(), [phi, w])
    assert calls == [True, False]
    torch.testing.assert_close(d_phi, ref_phi, rtol=0, atol=1e-12)
    torch.testing.assert_close(d_w, ref_w, rtol=0, atol=1e-12)
