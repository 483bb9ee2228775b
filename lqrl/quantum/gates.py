"""Gate matrices of the circuit engine: the paper's rotations (eq. 11-13) and the fixed gates.

Each rotation is R_P(theta) = exp(-i theta P / 2) for a Pauli matrix P. Its generator P / 2 has
eigenvalues +-1/2, so the two-term parameter-shift rule with shifts of +-pi/2 is exact for it.
Rotation functions broadcast over the angle's shape: an angle of shape [*b] gives [*b, 2, 2].
The complex dtype follows the angle's real dtype (float32 -> complex64, float64 -> complex128).
"""

from __future__ import annotations

import torch
from torch import Tensor

_COMPLEX_OF = {torch.float32: torch.complex64, torch.float64: torch.complex128}
_REAL_OF = {c: r for r, c in _COMPLEX_OF.items()}


def complex_dtype(dtype: torch.dtype) -> torch.dtype:
    """The complex dtype of a given precision: float32/complex64 -> complex64, and so on."""
    if dtype in _REAL_OF:
        return dtype
    if dtype in _COMPLEX_OF:
        return _COMPLEX_OF[dtype]
    raise ValueError(f"dtype {dtype} is not supported; use float32/complex64 or float64/complex128")


def real_dtype(dtype: torch.dtype) -> torch.dtype:
    """The real dtype of a given precision: complex64/float32 -> float32, and so on."""
    return _REAL_OF[complex_dtype(dtype)]


def _matrix(a: Tensor, b: Tensor, c: Tensor, d: Tensor) -> Tensor:
    return torch.stack((torch.stack((a, b), -1), torch.stack((c, d), -1)), -2)


def _half_angle(theta: Tensor) -> tuple[Tensor, Tensor, torch.dtype]:
    half = theta / 2
    return torch.cos(half), torch.sin(half), complex_dtype(theta.dtype)


def rx(theta: Tensor) -> Tensor:
    """R_x(theta) = [[cos(theta/2), -i sin(theta/2)], [-i sin(theta/2), cos(theta/2)]] (eq. 11)."""
    c, s, cdt = _half_angle(theta)
    c, ms = c.to(cdt), -1j * s.to(cdt)
    return _matrix(c, ms, ms, c)


def ry(theta: Tensor) -> Tensor:
    """R_y(theta) = [[cos(theta/2), -sin(theta/2)], [sin(theta/2), cos(theta/2)]] (eq. 12)."""
    c, s, cdt = _half_angle(theta)
    c, s = c.to(cdt), s.to(cdt)
    return _matrix(c, -s, s, c)


def rz(theta: Tensor) -> Tensor:
    """R_z(theta) = diag(exp(-i theta/2), exp(i theta/2)) (eq. 13)."""
    c, s, _ = _half_angle(theta)
    phase = torch.complex(c, s)
    zero = torch.zeros_like(phase)
    return _matrix(phase.conj(), zero, zero, phase)


ROTATIONS = {"rx": rx, "ry": ry, "rz": rz}


def hadamard(dtype: torch.dtype = torch.complex64, device: torch.device | None = None) -> Tensor:
    """H = [[1, 1], [1, -1]] / sqrt(2)."""
    return torch.tensor([[1, 1], [1, -1]], dtype=complex_dtype(dtype), device=device) / 2**0.5


def pauli_z(dtype: torch.dtype = torch.complex64, device: torch.device | None = None) -> Tensor:
    """Z = diag(1, -1); <Z> = |amplitude of 0|^2 - |amplitude of 1|^2 (eq. 14)."""
    return torch.tensor([[1, 0], [0, -1]], dtype=complex_dtype(dtype), device=device)


def cnot(dtype: torch.dtype = torch.complex64, device: torch.device | None = None) -> Tensor:
    """CNOT on (control, target) in the basis |control target>: flips target when control is 1."""
    m = torch.zeros(4, 4, dtype=complex_dtype(dtype), device=device)
    m[0, 0] = m[1, 1] = m[2, 3] = m[3, 2] = 1
    return m


def cz(dtype: torch.dtype = torch.complex64, device: torch.device | None = None) -> Tensor:
    """CZ = diag(1, 1, 1, -1): a phase of -1 on |11>; symmetric in its two wires."""
    return torch.diag(torch.tensor([1, 1, 1, -1], dtype=complex_dtype(dtype), device=device))
