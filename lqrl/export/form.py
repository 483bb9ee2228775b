"""A trained policy u = pi(x) as numbers and one formula, the source of every export format.

Two forms, both in float64 and both ending in the same head (eq. 15, then the plant's limits):

    pre = s q + b (quantum) or the MLP's output (mlp)
    u   = clip(u_min + ((1 + overshoot) tanh(pre) + 1) (u_max - u_min) / 2, u_min, u_max)

- quantum (eq. 14): t_i = tanh(x_i / scale_i), q = sum_j A_j cos(sum_i W_ij t_i + delta_j), the
  circuit's closed form (`lqrl.quantum.circuit.harmonics`: W = a m_j, the encoding amplitude a
  times the frequency vectors m_j in {-1, 0, 1}^3, 14 terms for 3 qubits): the exact <Z_0> of
  the policy circuit, with no simulation left in it;
- mlp: h_0 = x / scale, h_{k+1} = tanh(W_k h_k + c_k) for every hidden layer, pre = W h + c.

x = (z, v_r, v_e) [m, m/s, m/s], u [m/s^2]. `evaluate` computes a form with numpy, as the
reference the exported files are tested against besides the policy itself.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from lqrl.errors import InputError
from lqrl.policies import LearnedPolicy, MLPPolicy, QuantumPolicy
from lqrl.quantum import circuit

__all__ = ["FORMAT", "Head", "MLPForm", "PolicyForm", "QuantumForm", "evaluate", "policy_form"]

FORMAT = "lqrl-policy/1"
"""The JSON export's format tag."""


@dataclass(frozen=True)
class Head:
    """eq. 15's squashing and the clip to the plant's limits [m/s^2] (`lqrl.policies.base`)."""

    u_min: float
    u_max: float
    overshoot: float

    def apply(self, pre: np.ndarray) -> np.ndarray:
        half_span = 0.5 * (self.u_max - self.u_min)
        u = self.u_min + ((1.0 + self.overshoot) * np.tanh(pre) + 1.0) * half_span
        return np.clip(u, self.u_min, self.u_max)


@dataclass(frozen=True)
class QuantumForm:
    """The quantum policy (module docstring): input_scale [3], frequencies W [3, K] (rad, the
    encoding amplitude folded in), amplitudes A [K], phases delta [K] (rad), s, b."""

    input_scale: tuple[float, ...]
    frequencies: tuple[tuple[float, ...], ...]
    amplitudes: tuple[float, ...]
    phases: tuple[float, ...]
    s: float
    b: float
    head: Head
    kind: str = "quantum"

    def pre(self, x: np.ndarray) -> np.ndarray:
        t = np.tanh(x / np.asarray(self.input_scale))
        waves = np.cos(t @ np.asarray(self.frequencies) + np.asarray(self.phases))
        return self.s * (waves @ np.asarray(self.amplitudes)) + self.b


@dataclass(frozen=True)
class MLPForm:
    """The MLP policy (module docstring): input_scale [3], and per layer its weight [out, in]
    and bias [out], tanh between layers."""

    input_scale: tuple[float, ...]
    weights: tuple[tuple[tuple[float, ...], ...], ...]
    biases: tuple[tuple[float, ...], ...]
    head: Head
    kind: str = "mlp"

    def pre(self, x: np.ndarray) -> np.ndarray:
        h = x / np.asarray(self.input_scale)
        for k, (w, c) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ np.asarray(w).T + np.asarray(c)
            if k < len(self.weights) - 1:
                h = np.tanh(h)
        return h[..., 0]


PolicyForm = QuantumForm | MLPForm


def _floats(t: torch.Tensor) -> Any:
    return tuple(_floats(row) for row in t) if t.dim() else float(t)


def policy_form(policy: LearnedPolicy) -> PolicyForm:
    """The form of a trained policy, its numbers taken in float64 from the policy's own (a
    float32 policy's are exact in float64). A circuit under noise is refused (the form is the
    exact circuit's, as `lqrl verify`'s certificate is)."""
    head = Head(policy.u_min, policy.u_max, policy.overshoot)
    with torch.no_grad():
        if isinstance(policy, QuantumPolicy):
            vqc = policy.vqc
            if vqc.noise is not None:
                raise InputError(
                    "export: the circuit runs under noise (execution.noise); the export is the "
                    "exact circuit's function (leave execution.noise unset)"
                )
            form = circuit.harmonics(vqc.spec, vqc.weights.detach().to(torch.float64))
            return QuantumForm(
                input_scale=_floats(vqc.input_scale.to(torch.float64)),
                frequencies=_floats(vqc.encoding_scale * form.frequencies.T),
                amplitudes=_floats(form.amplitudes),
                phases=_floats(form.phases),
                s=float(policy.s),
                b=float(policy.b),
                head=head,
            )
        if isinstance(policy, MLPPolicy):
            linear = [m for m in policy.net if isinstance(m, torch.nn.Linear)]
            return MLPForm(
                input_scale=_floats(policy.input_scale.to(torch.float64)),
                weights=tuple(_floats(m.weight.to(torch.float64)) for m in linear),
                biases=tuple(_floats(m.bias.to(torch.float64)) for m in linear),
                head=head,
            )
    raise InputError(f"export: a {type(policy).__name__} is not a policy lqrl can export")


def evaluate(form: PolicyForm, x: np.ndarray) -> np.ndarray:
    """u [N] (m/s^2) of the form at states x [N, 3], in float64 with numpy."""
    return form.head.apply(form.pre(np.asarray(x, dtype=np.float64)))


def as_dict(form: PolicyForm) -> dict[str, Any]:
    """The form as the JSON export writes it (`FORMAT`)."""
    return {"format": FORMAT, **asdict(form)}


def from_dict(data: dict[str, Any]) -> PolicyForm:
    """The form of a JSON export (`as_dict`); anything else is an `InputError`."""
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(f"not an lqrl policy export (expected format {FORMAT})")
    # A shield exported beside the policy is read by `lqrl.export.shield.shield_from_dict`.
    fields = {k: v for k, v in data.items() if k not in ("format", "shield")}
    try:
        head = Head(**fields.pop("head"))
        kind = fields.get("kind")
        if kind == "quantum":
            return QuantumForm(**{**fields, "head": head})
        if kind == "mlp":
            return MLPForm(**{**fields, "head": head})
    except (KeyError, TypeError) as err:
        raise InputError(f"damaged lqrl policy export ({err})") from None
    raise InputError(f"lqrl policy export of unknown kind {kind!r}")
