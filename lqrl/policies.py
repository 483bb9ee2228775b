"""Controllers behind one interface: state in, u out (the classical ones; learned ones follow).

Every controller is a `torch.nn.Module` with `initial_memory(x0) -> memory [B, m]` and
`step(x, memory) -> (u, memory)`, x [B, 3] = (z, v_r, v_e) (eq. 1), u [B] the commanded ego
acceleration in m/s^2 (the plant clips it to [u_min, u_max]). Memory is explicit so that a
rollout stays a pure function: PID keeps its integral and previous error there; memoryless
controllers use m = 0 and implement `forward(x) -> u`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from lqrl.config import Config
from lqrl.errors import InputError
from lqrl.files import atomic_path
from lqrl.lyapunov import lqr_gain
from lqrl.quantum import VQC, circuit

__all__ = [
    "Controller",
    "LQRController",
    "LearnedPolicy",
    "LinearController",
    "MLPPolicy",
    "PIDController",
    "QuantumPolicy",
    "RowBatched",
    "ZeroController",
    "classical_controllers",
    "load_theta",
    "make_policy",
]


class Controller(nn.Module):
    """Base of all controllers; memoryless ones override `forward(x) -> u [B]`."""

    def initial_memory(self, x0: Tensor) -> Tensor:
        """Memory at the start of an episode, [B, m]."""
        return x0.new_zeros(x0.shape[0], 0)

    def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        """(u [B] in m/s^2, next memory) at state x [B, 3]."""
        return self(x), memory


class ZeroController(Controller):
    """u = 0: the ego keeps its speed; the floor every controller must beat."""

    def forward(self, x: Tensor) -> Tensor:
        return torch.zeros_like(x[..., 0])


class LinearController(Controller):
    """u = k_z z + k_vr v_r: the constant-time-headway law (k1, k2), and the LQR's form."""

    def __init__(self, k_z: float, k_vr: float) -> None:
        super().__init__()
        self.k_z = k_z
        self.k_vr = k_vr

    def forward(self, x: Tensor) -> Tensor:
        return self.k_z * x[..., 0] + self.k_vr * x[..., 1]

    def extra_repr(self) -> str:
        return f"k_z={self.k_z:.4g}, k_vr={self.k_vr:.4g}"


class LQRController(LinearController):
    """The discrete LQR on (z, v_r) for the reward's weights: the optimal reference for this
    linear plant and quadratic cost (see `lqrl.lyapunov.lqr_gain`)."""

    def __init__(self, cfg: Config) -> None:
        super().__init__(*lqr_gain(cfg.plant, cfg.reward))


class PIDController(Controller):
    """PID on the spacing error: u = kp z + ki sum(z dt) + kd (z - z_prev) / dt.

    Memory [B, 2] = (integral of z [m s], previous z [m]); the derivative is the backward
    difference of the measured z (z_dot itself contains u, eq. 2), zero at the first step.
    """

    def __init__(self, kp: float, ki: float, kd: float, dt: float) -> None:
        super().__init__()
        self.kp, self.ki, self.kd, self.dt = kp, ki, kd, dt

    def initial_memory(self, x0: Tensor) -> Tensor:
        return torch.stack((torch.zeros_like(x0[..., 0]), x0[..., 0]), dim=-1)

    def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        z = x[..., 0]
        integral = memory[..., 0] + z * self.dt
        derivative = (z - memory[..., 1]) / self.dt
        u = self.kp * z + self.ki * integral + self.kd * derivative
        return u, torch.stack((integral, z), dim=-1)

    def extra_repr(self) -> str:
        return f"kp={self.kp:.4g}, ki={self.ki:.4g}, kd={self.kd:.4g}, dt={self.dt:.4g}"


def classical_controllers(cfg: Config) -> dict[str, Controller]:
    """Zero, PID, CTH and LQR with the configured gains, by name."""
    gains = cfg.controllers
    return {
        "zero": ZeroController(),
        "pid": PIDController(gains.pid.kp, gains.pid.ki, gains.pid.kd, cfg.plant.dt),
        "cth": LinearController(gains.cth.k1, gains.cth.k2),
        "lqr": LQRController(cfg),
    }


class LearnedPolicy(Controller):
    """A memoryless learned policy u = pi_theta(x) whose parameters form one flat vector theta.

    theta is the concatenation of the parameters in `theta_parameters()` order
    (`parameter_names`). `functional(x, theta)` evaluates the policy for rows of theta [K, P]
    against episodes x [K, B, 3] without touching the module's own parameters, which is how
    finite differences run all perturbed policies in one batched rollout. `save`/`load` write
    theta as float64 to an .npy file (the paper's agent.npy).
    """

    u_min: float
    u_max: float

    def theta_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """(name, parameter) in theta's order; default: registration order."""
        return list(self.named_parameters())

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.theta_parameters())

    @property
    def parameter_shapes(self) -> tuple[tuple[int, ...], ...]:
        return tuple(tuple(p.shape) for _, p in self.theta_parameters())

    @property
    def n_params(self) -> int:
        """P, the length of theta."""
        return sum(p.numel() for _, p in self.theta_parameters())

    def describe_theta(self) -> str:
        """What theta holds, e.g. 'vqc.weights [2, 3, 3], s [], b []'."""
        return ", ".join(
            f"{name} {list(shape)}"
            for name, shape in zip(self.parameter_names, self.parameter_shapes, strict=True)
        )

    def theta(self) -> Tensor:
        """The flat parameter vector [P] (a copy, detached)."""
        return torch.cat([p.detach().reshape(-1) for _, p in self.theta_parameters()])

    def set_theta(self, theta: Tensor) -> None:
        """Overwrite the parameters from a flat vector [P]."""
        if tuple(theta.shape) != (self.n_params,):
            raise InputError(
                f"theta: expected a vector of {self.n_params} values ({self.describe_theta()}), "
                f"got shape {tuple(theta.shape)}"
            )
        with torch.no_grad():
            parts = self.unflatten(theta[None].to(self.theta().dtype))
            for (_, p), value in zip(self.theta_parameters(), parts, strict=True):
                p.copy_(value[0])

    def unflatten(self, theta: Tensor) -> list[Tensor]:
        """Rows of theta [K, P] -> one tensor [K, *shape] per parameter."""
        sizes = [p.numel() for _, p in self.theta_parameters()]
        parts = theta.split(sizes, dim=-1)
        return [
            part.reshape(*theta.shape[:-1], *shape)
            for part, shape in zip(parts, self.parameter_shapes, strict=True)
        ]

    def squash(self, a: Tensor) -> Tensor:
        """u = u_min + (tanh(a) + 1) (u_max - u_min) / 2: tanh rescaled linearly (eq. 15)."""
        return self.u_min + 0.5 * (torch.tanh(a) + 1.0) * (self.u_max - self.u_min)

    def functional(self, x: Tensor, theta: Tensor) -> Tensor:
        """u [K, B] for states x [K, B, 3] under parameter rows theta [K, P]."""
        raise NotImplementedError

    def save(self, path: str | Path) -> None:
        """Write theta (float64) to an .npy file, atomically."""
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.save(f, self.theta().to(torch.float64).cpu().numpy(), allow_pickle=False)

    def load(self, path: str | Path) -> None:
        """Read theta from an .npy file written by `save`; a wrong or damaged file is an
        `InputError` naming the file and what was expected."""
        self.set_theta(load_theta(path, self.n_params, self.describe_theta()))


def load_theta(path: str | Path, n_params: int, described: str) -> Tensor:
    """theta [P] from an .npy file (allow_pickle=False), checked for shape and finiteness."""
    path = Path(path)
    expected = f"a float vector of {n_params} parameters ({described})"
    try:
        with open(path, "rb") as f:
            magic = f.read(6)
    except FileNotFoundError:
        raise InputError(f"{path}: no such agent file") from None
    except OSError as err:
        raise InputError(f"{path}: cannot read agent file ({err.strerror})") from None
    # np.load would take anything without the .npy (or .npz zip) magic for a pickle.
    if magic != b"\x93NUMPY" and not magic.startswith(b"PK"):
        raise InputError(f"{path}: not a .npy file (no NumPy header); expected {expected}")
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        # Truncated data, object arrays and damaged headers all end here.
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise InputError(f"{path}: not a readable .npy agent file ({reason})") from None
    if not isinstance(array, np.ndarray):
        raise InputError(f"{path}: holds several arrays (.npz), expected {expected}")
    if array.shape != (n_params,) or not np.issubdtype(array.dtype, np.floating):
        raise InputError(
            f"{path}: expected {expected}, got {array.dtype} array of shape {array.shape}"
        )
    if not np.isfinite(array).all():
        raise InputError(f"{path}: holds NaN or Inf parameters")
    return torch.from_numpy(array.astype(np.float64))


class QuantumPolicy(LearnedPolicy):
    """The paper's quantum policy (section III-E): u = rescale(tanh(s <Z>(x) + b)) (eq. 14-15).

    The state x = (z, v_r, v_e) [m, m/s, m/s] is normalised by `input_scale` (one scale per
    component, same units) and encoded as angles phi_i = a tanh(x_i / scale_i) (rad), one R_y
    per qubit (3 qubits); `n_layers` layers of R_x R_y R_z + CNOT entangler follow, and the
    readout <Z> in [-1, 1] is squashed to u in [u_min, u_max] m/s^2. theta = (circuit weights
    [n_layers, 3, 3] rad, s, b): 20 values for 2 layers.

    `init="linear"` starts at a circuit whose response is linear in (phi_z, phi_vr) for small
    angles and blind to phi_ve: with angles R_x(pi/2) on q0 and R_y(pi/2) on q1 in layer 1,
    R_x(pi/2), R_y(-pi/4) on q1 and R_y(-pi/2) on q2 in layer 2 (all others 0),
    d<Z>/dphi = (1/sqrt 2, 1/sqrt 2, 0) at phi_z = phi_vr = 0 for every phi_ve and <Z> = 0 there,
    so u is a saturated proportional law in (z, v_r) -- the LQR's form -- and training
    only tunes gains. Seeded noise of `init_spread` rad on every angle breaks the symmetry.
    `init="random"` is the engine's uniform [-pi, pi) draw. s starts at `s0`, b at `b0`.
    """

    def __init__(
        self,
        u_min: float,
        u_max: float,
        input_scale: Sequence[float] = (1.0, 1.0, 1.0),
        *,
        n_layers: int = 2,
        entangler: str = "ring",
        encoding_scale: float = math.pi,
        init: str = "linear",
        init_spread: float = 0.0,
        s0: float = 1.0,
        b0: float = 0.0,
        diff_method: str = "backprop",
        dtype: torch.dtype = torch.float32,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if not u_min < u_max:
            raise InputError(f"u_min {u_min} must be below u_max {u_max}")
        self.u_min, self.u_max = float(u_min), float(u_max)
        cdtype = torch.complex128 if dtype in (torch.float64, torch.complex128) else torch.complex64
        self.vqc = VQC(
            n_qubits=3,
            n_layers=n_layers,
            entangler=entangler,
            input_scale=list(input_scale),
            encoding_scale=encoding_scale,
            diff_method=diff_method,
            dtype=cdtype,
            generator=generator,
        )
        real = self.vqc.weights.dtype
        if init == "linear":
            if n_layers < 2:
                raise InputError("policy.init=linear needs n_layers >= 2")
            weights = torch.zeros(self.vqc.spec.weight_shape, dtype=real)
            half, quarter = math.pi / 2, math.pi / 4
            weights[0, 0, 0], weights[0, 1, 1] = half, half
            weights[1, 1, 0], weights[1, 1, 1], weights[1, 2, 1] = half, -quarter, -half
            noise = torch.randn(weights.shape, generator=generator, dtype=torch.float64)
            with torch.no_grad():
                self.vqc.weights.copy_(weights + init_spread * noise.to(real))
        elif init != "random":
            raise InputError(f"policy.init must be 'linear' or 'random', got {init!r}")
        self.s = nn.Parameter(torch.tensor(float(s0), dtype=real))
        self.b = nn.Parameter(torch.tensor(float(b0), dtype=real))

    def theta_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """theta = (circuit weights, s, b), the paper's order (appendix A)."""
        return [("vqc.weights", self.vqc.weights), ("s", self.s), ("b", self.b)]

    @classmethod
    def from_config(
        cls,
        cfg: Config,
        diff_method: str = "backprop",
        dtype: torch.dtype = torch.float32,
        generator: torch.Generator | None = None,
    ) -> QuantumPolicy:
        """The policy `cfg.policy` describes, for the plant's limits."""
        pol = cfg.policy
        return cls(
            cfg.plant.u_min,
            cfg.plant.u_max,
            pol.input_scale,
            n_layers=pol.n_layers,
            entangler=pol.entangler,
            encoding_scale=pol.encoding_scale,
            init=pol.init,
            init_spread=pol.init_spread,
            s0=pol.s0,
            b0=pol.b0,
            diff_method=diff_method,
            dtype=dtype,
            generator=generator,
        )

    def forward(self, x: Tensor) -> Tensor:
        """u [B] (m/s^2) for states x [B, 3], the circuit differentiated by its diff_method."""
        return self.squash(self.s * self.vqc(x) + self.b)

    def functional(self, x: Tensor, theta: Tensor) -> Tensor:
        weights, s, b = self.unflatten(theta)
        spec = self.vqc.spec
        evaluate = circuit.expval_fused if self.vqc.uses_fused else circuit.expval_gates
        # Weights [K, 1, L, n, 3] broadcast against the episodes' angles [K, B, 1, n].
        expval = evaluate(spec, self.vqc.encode(x), weights[:, None])
        return self.squash(s[:, None] * expval + b[:, None])


class MLPPolicy(LearnedPolicy):
    """The classical row: u = rescale(tanh(f(x / input_scale))), f a tanh MLP (eq. 15 squashing).

    Same interface, normalisation and output squashing as `QuantumPolicy`; `hidden` gives the
    hidden widths. Weights start uniform in +-1/sqrt(fan_in) (PyTorch's nn.Linear rule) from
    the given generator, the output layer scaled by `init_gain`.
    """

    def __init__(
        self,
        u_min: float,
        u_max: float,
        input_scale: Sequence[float] = (1.0, 1.0, 1.0),
        *,
        hidden: Sequence[int] = (16,),
        init_gain: float = 1.0,
        dtype: torch.dtype = torch.float32,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if not u_min < u_max:
            raise InputError(f"u_min {u_min} must be below u_max {u_max}")
        self.u_min, self.u_max = float(u_min), float(u_max)
        real = torch.float64 if dtype in (torch.float64, torch.complex128) else torch.float32
        self.register_buffer("input_scale", torch.tensor(list(input_scale), dtype=real))
        widths = [3, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, (fan_in, fan_out) in enumerate(itertools.pairwise(widths)):
            bound = 1.0 / math.sqrt(fan_in) * (init_gain if i == len(widths) - 2 else 1.0)
            w = torch.empty(fan_out, fan_in, dtype=real)
            b = torch.empty(fan_out, dtype=real)
            w.uniform_(-bound, bound, generator=generator)
            b.uniform_(-bound, bound, generator=generator)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    @classmethod
    def from_config(
        cls,
        cfg: Config,
        dtype: torch.dtype = torch.float32,
        generator: torch.Generator | None = None,
    ) -> MLPPolicy:
        pol = cfg.policy
        return cls(
            cfg.plant.u_min,
            cfg.plant.u_max,
            pol.input_scale,
            hidden=pol.hidden,
            init_gain=pol.mlp_init_gain,
            dtype=dtype,
            generator=generator,
        )

    def _net(self, x: Tensor, weights: Sequence[Tensor], biases: Sequence[Tensor]) -> Tensor:
        h = x.to(self.input_scale.dtype) / self.input_scale
        for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
            h = h @ w.mT + b.unsqueeze(-2)
            if i < len(weights) - 1:
                h = torch.tanh(h)
        return self.squash(h[..., 0])

    def forward(self, x: Tensor) -> Tensor:
        """u [B] (m/s^2) for states x [B, 3]."""
        return self._net(x, list(self.weights), list(self.biases))

    def functional(self, x: Tensor, theta: Tensor) -> Tensor:
        parts = self.unflatten(theta)
        n = len(self.weights)
        return self._net(x, parts[:n], parts[n:])


class RowBatched(Controller):
    """K parameter rows of one policy as a single controller over K x B episodes.

    The rollout's batch is the flattened [K * B] (row-major: row k holds episodes
    k*B .. k*B + B - 1); each step reshapes x to [K, B, 3] and evaluates
    `policy.functional(x, theta)`, so theta rows broadcast against the episodes.
    """

    def __init__(self, policy: LearnedPolicy, theta: Tensor) -> None:
        super().__init__()
        self.policy = policy
        self.rows = theta

    def forward(self, x: Tensor) -> Tensor:
        k = self.rows.shape[0]
        u = self.policy.functional(x.reshape(k, -1, 3), self.rows)
        return u.reshape(-1)


def make_policy(
    cfg: Config,
    diff_method: str = "backprop",
    dtype: torch.dtype = torch.float32,
    generator: torch.Generator | None = None,
) -> LearnedPolicy:
    """The learned policy `cfg.policy.kind` names ('quantum' or 'mlp')."""
    if cfg.policy.kind == "mlp":
        return MLPPolicy.from_config(cfg, dtype=dtype, generator=generator)
    return QuantumPolicy.from_config(cfg, diff_method=diff_method, dtype=dtype, generator=generator)
