"""Matrix-free statevector operations.

A state of n qubits is a complex tensor of shape [*batch, 2, ..., 2] (n wire axes, wire 0 first,
so wire 0 is the most significant bit of a flattened basis index, as in PennyLane). Gates act on
the wire axes by slicing the |0> and |1> halves of a wire and recombining them; nothing here
builds a 2^n x 2^n matrix. An angle broadcasts against the batch: a scalar (one weight for every
element) or a tensor of the batch's shape (one encoding angle per element). The state's batch
grows to the broadcast shape when the angle has more batch dimensions than the state.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lqrl.quantum.gates import complex_dtype, real_dtype
from lqrl.quantum.shots import estimate_expval


def _check_qubits(n_qubits: int) -> None:
    if not isinstance(n_qubits, int) or n_qubits < 1:
        raise ValueError(f"n_qubits must be an integer >= 1, got {n_qubits!r}")


def _axis(state: Tensor, wire: int, n_qubits: int) -> int:
    _check_state(state, n_qubits)
    if not isinstance(wire, int) or not 0 <= wire < n_qubits:
        raise ValueError(f"wire {wire!r} is out of range for {n_qubits} qubits (0..{n_qubits - 1})")
    return wire - n_qubits


def _check_state(state: Tensor, n_qubits: int) -> None:
    _check_qubits(n_qubits)
    if state.dim() < n_qubits or any(s != 2 for s in state.shape[state.dim() - n_qubits :]):
        raise ValueError(
            f"state of shape {tuple(state.shape)} is not a {n_qubits}-qubit statevector "
            f"[*batch, {', '.join(['2'] * n_qubits)}]"
        )


def batch_shape(state: Tensor, n_qubits: int) -> torch.Size:
    """The batch part of a state's shape."""
    _check_state(state, n_qubits)
    return state.shape[: state.dim() - n_qubits]


def zero_state(
    n_qubits: int,
    batch: tuple[int, ...] | torch.Size = (),
    dtype: torch.dtype = torch.complex64,
    device: torch.device | str | None = None,
) -> Tensor:
    """|0...0> with the given batch shape."""
    _check_qubits(n_qubits)
    state = torch.zeros((*batch, *([2] * n_qubits)), dtype=complex_dtype(dtype), device=device)
    state[(..., *([0] * n_qubits))] = 1
    return state


def _angle(theta: Tensor | float, state: Tensor, n_qubits: int) -> Tensor:
    if not isinstance(theta, Tensor):
        theta = torch.tensor(theta, dtype=real_dtype(state.dtype), device=state.device)
    if theta.is_complex():
        raise ValueError("a rotation angle must be real")
    batch = batch_shape(state, n_qubits)
    try:
        torch.broadcast_shapes(theta.shape, batch)
    except RuntimeError:
        raise ValueError(
            f"angle of shape {tuple(theta.shape)} does not broadcast against the state's batch "
            f"shape {tuple(batch)}"
        ) from None
    # One trailing axis per remaining wire, so the angle lines up with a half-state slice.
    return theta.reshape(theta.shape + (1,) * (n_qubits - 1))


def _halves(state: Tensor, axis: int) -> tuple[Tensor, Tensor]:
    return state.select(axis, 0), state.select(axis, 1)


def apply_rx(state: Tensor, theta: Tensor | float, wire: int, n_qubits: int) -> Tensor:
    """R_x(theta) on one wire (eq. 11)."""
    axis = _axis(state, wire, n_qubits)
    theta = _angle(theta, state, n_qubits)
    c, s = torch.cos(theta / 2), torch.sin(theta / 2)
    a0, a1 = _halves(state, axis)
    return torch.stack((c * a0 - 1j * (s * a1), c * a1 - 1j * (s * a0)), axis)


def apply_ry(state: Tensor, theta: Tensor | float, wire: int, n_qubits: int) -> Tensor:
    """R_y(theta) on one wire (eq. 12)."""
    axis = _axis(state, wire, n_qubits)
    theta = _angle(theta, state, n_qubits)
    c, s = torch.cos(theta / 2), torch.sin(theta / 2)
    a0, a1 = _halves(state, axis)
    return torch.stack((c * a0 - s * a1, s * a0 + c * a1), axis)


def apply_rz(state: Tensor, theta: Tensor | float, wire: int, n_qubits: int) -> Tensor:
    """R_z(theta) on one wire (eq. 13)."""
    axis = _axis(state, wire, n_qubits)
    theta = _angle(theta, state, n_qubits)
    phase = torch.polar(torch.ones_like(theta), theta / 2)
    a0, a1 = _halves(state, axis)
    return torch.stack((phase.conj() * a0, phase * a1), axis)


APPLY_ROTATION = {"rx": apply_rx, "ry": apply_ry, "rz": apply_rz}


def apply_h(state: Tensor, wire: int, n_qubits: int) -> Tensor:
    """Hadamard on one wire."""
    axis = _axis(state, wire, n_qubits)
    a0, a1 = _halves(state, axis)
    return torch.stack((a0 + a1, a0 - a1), axis) * 2**-0.5


def _pair_axes(state: Tensor, control: int, target: int, n_qubits: int) -> tuple[int, int]:
    c_axis, t_axis = _axis(state, control, n_qubits), _axis(state, target, n_qubits)
    if control == target:
        raise ValueError(f"control and target must differ, both are wire {control}")
    # Axes are negative; removing the control axis shifts the wires before it by one.
    return c_axis, t_axis + 1 if target < control else t_axis


def apply_cnot(state: Tensor, control: int, target: int, n_qubits: int) -> Tensor:
    """CNOT: flip the target wire on the control's |1> half."""
    c_axis, t_axis = _pair_axes(state, control, target, n_qubits)
    a0, a1 = _halves(state, c_axis)
    return torch.stack((a0, a1.flip(t_axis)), c_axis)


def apply_cz(state: Tensor, control: int, target: int, n_qubits: int) -> Tensor:
    """CZ: a phase of -1 on the part where both wires are |1>."""
    c_axis, t_axis = _pair_axes(state, control, target, n_qubits)
    a0, a1 = _halves(state, c_axis)
    b0, b1 = _halves(a1, t_axis)
    return torch.stack((a0, torch.stack((b0, -b1), t_axis)), c_axis)


def probabilities(state: Tensor, n_qubits: int, wires: list[int] | None = None) -> Tensor:
    """Born-rule probabilities [*batch, 2^k] of the basis states of `wires` (all by default),
    the first listed wire the most significant bit."""
    _check_state(state, n_qubits)
    wires = list(range(n_qubits)) if wires is None else list(wires)
    axes = [_axis(state, w, n_qubits) for w in wires]
    if len(set(wires)) != len(wires):
        raise ValueError(f"wires must be distinct, got {wires}")
    p = state.real**2 + state.imag**2
    others = [a for a in range(-n_qubits, 0) if a not in axes]
    if others:
        p = p.sum(dim=others, keepdim=True)
    # After the sum, bring the requested wires into the requested order, then flatten.
    keep = [a for a in range(-n_qubits, 0) if a in axes]
    p = p.reshape(*p.shape[: p.dim() - n_qubits], *([2] * len(keep)))
    order = [keep.index(a) for a in axes]
    lead = p.dim() - len(keep)
    p = p.permute(*range(lead), *(lead + i for i in order))
    return p.reshape(*p.shape[:lead], 2 ** len(wires))


def expval_z(state: Tensor, wire: int, n_qubits: int) -> Tensor:
    """<Z> on one wire: P(0) - P(1) (eq. 14), shape [*batch], real."""
    p = probabilities(state, n_qubits, [wire])
    return p[..., 0] - p[..., 1]


def sample_expval_z(
    state: Tensor, wire: int, n_qubits: int, shots: int, generator: torch.Generator | None = None
) -> Tensor:
    """Finite-shot estimate of <Z> on one wire: (n_0 - n_1) / shots, n_0 ~ Binomial(shots, P(0)).

    What a device returns after `shots` measurements; its standard error is
    sqrt((1 - <Z>^2) / shots). Not differentiable.
    """
    p0 = probabilities(state, n_qubits, [wire])[..., 0]
    return estimate_expval(2.0 * p0 - 1.0, shots, generator)
