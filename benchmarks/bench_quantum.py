"""Circuit engine speed against PennyLane, side by side in one process.

The circuit is the paper's policy circuit: 3 qubits, R_y(pi tanh x) encoding, 2 layers of
R_x R_y R_z and a CNOT ring (0->1, 1->2, 2->0), <Z_0>. For each batch size it reports forward
evaluations per second (no autograd) and the milliseconds of one forward + backward to the
weights, for lqrl's three diff methods (autograd, param-shift and finite-diff; fused and gate by
gate) and PennyLane default.qubit with the torch interface (backprop and parameter-shift). Ratios
are against PennyLane backprop at the same batch, measured in the same run.

    python benchmarks/bench_quantum.py [--batches 1 64 4096 65536] [--budget 0.6] [--rounds 3]
                                       [--out FILE]
"""

from __future__ import annotations

import argparse
import math
import platform
import time
from collections.abc import Callable

import torch

from lqrl.quantum import VQC, DiffMethod


def timed(fn: Callable[[], object], budget: float, min_reps: int = 3) -> float:
    """Best seconds per call over repeats filling about `budget` seconds, after a warm-up.

    The minimum, as timeit advises: on a shared machine other load only ever adds time.
    """
    fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < min_reps or time.perf_counter() - start < budget:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if len(times) >= 1000:
            break
    return min(times)


def lqrl_case(diff_method: str, fuse: bool) -> tuple[Callable, Callable]:
    model = VQC(diff_method=diff_method, fuse=fuse, generator=torch.Generator().manual_seed(0))

    def forward(x: torch.Tensor) -> None:
        with torch.no_grad():
            model(x)

    def gradient(x: torch.Tensor) -> None:
        model.zero_grad()
        model(x).sum().backward()

    return forward, gradient


def pennylane_case(diff_method: str) -> tuple[Callable, Callable]:
    import pennylane as qml

    dev = qml.device("default.qubit", wires=3)
    weights = torch.rand(2, 3, 3, generator=torch.Generator().manual_seed(0)) * 2 * math.pi

    @qml.qnode(dev, interface="torch", diff_method=diff_method)
    def circuit(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        phi = math.pi * torch.tanh(x)
        for q in range(3):
            qml.RY(phi[..., q], wires=q)
        for layer in range(2):
            for q in range(3):
                qml.RX(w[layer, q, 0], wires=q)
                qml.RY(w[layer, q, 1], wires=q)
                qml.RZ(w[layer, q, 2], wires=q)
            for q in range(3):
                qml.CNOT(wires=[q, (q + 1) % 3])
        return qml.expval(qml.PauliZ(0))

    def forward(x: torch.Tensor) -> None:
        with torch.no_grad():
            circuit(x, weights)

    def gradient(x: torch.Tensor) -> None:
        w = weights.clone().requires_grad_()
        torch.sum(circuit(x, w)).backward()

    return forward, gradient


def targets(measured: dict[int, dict[str, tuple[float, float]]]) -> str:
    """The issue's targets for this machine, each with its measured figure."""
    lines = []

    def get(batch: int, name: str, k: int) -> float | None:
        return measured.get(batch, {}).get(name, (None, None))[k]

    fused, shift = "lqrl autograd (fused)", "lqrl param-shift (fused)"
    pl_bp, pl_ps = "PennyLane backprop", "PennyLane parameter-shift"
    if (a := get(4096, fused, 0)) and (b := get(4096, pl_bp, 0)):
        lines.append(f"forward at batch 4096 vs PennyLane backprop: {b / a:.1f}x (target >= 10x)")
    if a := get(4096, fused, 1):
        lines.append(f"autograd gradient at batch 4096: {a * 1e3:.2f} ms (target <= 3 ms)")
    if a := get(1, fused, 0):
        lines.append(f"forward at batch 1: {a * 1e3:.3f} ms (target <= 0.3 ms)")
    if a := get(1, shift, 1):
        lines.append(f"parameter-shift gradient at batch 1: {a * 1e3:.2f} ms (target <= 1.5 ms)")
        if b := get(1, pl_ps, 1):
            lines.append(f"parameter-shift gradient at batch 1 vs PennyLane's: {b / a:.0f}x")
    return "".join(f"\n- {line}" for line in lines) + "\n" if lines else ""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 4096, 65536])
    parser.add_argument("--budget", type=float, default=0.6, help="seconds per measurement")
    parser.add_argument("--rounds", type=int, default=3, help="round-robin passes per batch")
    parser.add_argument("--no-pennylane", action="store_true")
    parser.add_argument("--out", help="also write the Markdown table here")
    args = parser.parse_args()

    cases: dict[str, tuple[Callable, Callable]] = {}
    for method in DiffMethod:
        for fuse in (True, False):
            cases[f"lqrl {method} ({'fused' if fuse else 'gates'})"] = lqrl_case(method, fuse)
    if not args.no_pennylane:
        for method in ("backprop", "parameter-shift"):
            cases[f"PennyLane {method}"] = pennylane_case(method)

    rows = []
    measured: dict[int, dict[str, tuple[float, float]]] = {}
    for batch in args.batches:
        x = torch.randn(batch, 3, generator=torch.Generator().manual_seed(1))
        results: dict[str, tuple[float, float]] = {}
        # Round-robin over the cases, keeping each one's best: a burst of other load on a
        # shared machine then slows one round of every case instead of all rounds of one.
        for _ in range(args.rounds):
            for name, (forward, gradient) in cases.items():
                t_fwd = timed(lambda f=forward, x=x: f(x), args.budget / args.rounds)
                t_grad = timed(lambda g=gradient, x=x: g(x), args.budget / args.rounds)
                best = results.get(name, (math.inf, math.inf))
                results[name] = (min(best[0], t_fwd), min(best[1], t_grad))
        for name, (t_fwd, t_grad) in results.items():
            print(
                f"batch {batch:>6}  {name:<30} fwd {t_fwd * 1e3:9.3f} ms  "
                f"grad {t_grad * 1e3:9.3f} ms",
                flush=True,
            )
        measured[batch] = results
        base = results.get("PennyLane backprop")
        for name, (t_fwd, t_grad) in results.items():
            ratio_f = f"{base[0] / t_fwd:.1f}x" if base else "-"
            ratio_g = f"{base[1] / t_grad:.1f}x" if base else "-"
            rows.append((batch, name, batch / t_fwd, t_fwd * 1e3, ratio_f, t_grad * 1e3, ratio_g))

    header = (
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"{platform.processor() or platform.machine()}\n\n"
        "| batch | method | forward evals/s | forward ms | forward vs PL backprop "
        "| fwd+bwd ms | fwd+bwd vs PL backprop |\n|---:|---|---:|---:|---:|---:|---:|\n"
    )
    table = header + "".join(
        f"| {b} | {n} | {e:,.0f} | {f:.3f} | {rf} | {g:.3f} | {rg} |\n"
        for b, n, e, f, rf, g, rg in rows
    )
    table += targets(measured)
    print("\n" + table)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(table)


if __name__ == "__main__":
    main()
