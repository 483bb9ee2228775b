"""`lqrl demo`: the README's main job on the embedded defaults, printed as a short report."""

from __future__ import annotations

import time

import torch

from lqrl.quantum import DIFF_METHODS, VQC


def circuit_report(seed: int = 0, batch: int = 64) -> str:
    """The policy circuit's gradient by each diff method, side by side, in complex128."""
    generator = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, 3, generator=generator, dtype=torch.float64)
    lines = [
        "Policy circuit: 3 qubits, R_y(pi tanh x) encoding, 2 layers of R_x R_y R_z + CNOT ring, "
        "<Z_0>",
        f"Gradient of sum <Z_0> over {batch} inputs, to weights and inputs (complex128):",
        f"  {'method':<16} {'max |diff| vs backprop':>23} {'wall ms':>9}",
    ]
    reference = None
    for method in DIFF_METHODS:
        model = VQC(
            diff_method=method,
            dtype=torch.complex128,
            generator=torch.Generator().manual_seed(seed),
        )
        model(x).sum()  # warm-up, so the wall time is the steady-state cost
        xx = x.clone().requires_grad_()
        start = time.perf_counter()
        model(xx).sum().backward()
        wall = (time.perf_counter() - start) * 1e3
        grad = torch.cat((model.weights.grad.reshape(-1), xx.grad.reshape(-1)))
        reference = grad if reference is None else reference
        lines.append(f"  {method:<16} {(grad - reference).abs().max().item():>23.2e} {wall:>9.2f}")
    return "\n".join(lines)


def controllers_report() -> str:
    """The classical references on the paper scenario with the embedded default config."""
    from lqrl.config import Config
    from lqrl.envs import evaluate, format_table, make_episodes
    from lqrl.policies import classical_controllers

    cfg = Config()
    x0, lead = make_episodes(cfg, dtype=torch.float64)
    table = format_table(evaluate(classical_controllers(cfg), x0, lead, cfg))
    return (
        f"Classical controllers on the paper scenario ({lead.steps} steps of {lead.dt} s):\n{table}"
    )


def run_demo(seed: int = 0) -> None:
    """Print the demo report: the circuit's three gradients, then the controllers' table."""
    print(circuit_report(seed))
    print()
    print(controllers_report())
