"""Circuit engine speed: lqrl against its own previous code and against the peers installed, side
by side in one process, on one intra-op thread.

Three parts, each printing Markdown:

- `--table` (default with `--targets`): the paper's policy circuit (3 qubits, R_y(pi tanh x)
  encoding, 2 layers of R_x R_y R_z, a CNOT ring, <Z_0>) at each batch, forward (no autograd)
  and one forward + backward to the weights, for lqrl's diff methods on its default path and
  gate by gate, lqrl as it was before this change ("main": the `--ref` revision's
  lqrl/quantum, loaded from git into a temporary package), and the peers installed: PennyLane
  default.qubit (torch, backprop; broadcasting over the batch) and lightning.qubit (adjoint),
  qulacs (a loop over the batch: it has no batch axis) and Qiskit Aer's EstimatorV2 (forward
  only). Every peer is checked to agree with lqrl to 1e-6 first.
- `--targets`: the figures the engine is held to (docs/results/circuit-benchmark.md): batch 1
  forward and forward + gradient; the exported policy in C (a compiled harness timing 10^6 calls)
  and in onnxruntime; batch 4096 forward against "main"; parameter-shift against autograd at 2 and 6
  layers; 6 qubits against the best peer; and the rollout's cost per step (the default agent's
  policy, bound, on the paper scenario) against "main".
- `--lean`: the small-batch closed form (`lqrl.quantum.lean`) against the torch paths it
  replaces, 1 to 6 qubits, batches 1 to 256, with and without a gradient: where it stops
  paying (`LEAN_MAX_WORK`).
- `--fusion`: forward times of every evaluator (gate by gate, fused cold and cached, the closed
  form cached) for 1 to 10 qubits, 1 to 12 layers and batches 1, 64 and 4096, the fit of
  `lqrl.quantum.fusion`'s cost model to them (printed as the COEFFICIENTS to paste there) and
  how often the rule picks the measured fastest.

Every figure is the median over `--rounds` interleaved rounds (each round times every case in
turn, so a burst of other load slows one round of every case, not all rounds of one), each
round's figure the mean over calls filling `--budget` seconds / rounds.

    python benchmarks/bench_quantum.py [--table] [--targets] [--fusion] [--lean]
        [--batches 1 64 4096] [--budget 0.6] [--rounds 5] [--ref main] [--out FILE]
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import math
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from lqrl.quantum import VQC, circuit, fusion

ROOT = Path(__file__).resolve().parents[1]
Case = Callable[[], object]


def per_call(fn: Case, seconds: float, min_calls: int = 2) -> float:
    """Mean seconds per call over calls filling about `seconds`, after one untimed call."""
    fn()
    calls, start = 0, time.perf_counter()
    while calls < min_calls or time.perf_counter() - start < seconds:
        fn()
        calls += 1
    return (time.perf_counter() - start) / calls


def interleaved(cases: dict[str, Case], budget: float, rounds: int) -> dict[str, float]:
    """The median over `rounds` of each case's seconds per call, the cases timed in turn."""
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(rounds):
        for name, fn in cases.items():
            times[name].append(per_call(fn, budget / rounds))
    return {name: statistics.median(t) for name, t in times.items()}


def load_reference(ref: str) -> object:
    """lqrl/quantum of git revision `ref` as the package `lqrl_ref_quantum` (its own modules
    importing each other under that name), from a temporary folder put on sys.path."""
    folder = Path(tempfile.mkdtemp(prefix="lqrl-ref-"))
    package = folder / "lqrl_ref_quantum"
    package.mkdir()
    names = subprocess.run(
        ["git", "-C", str(ROOT), "ls-tree", "--name-only", f"{ref}:lqrl/quantum"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    for name in names:
        if name.endswith(".py"):
            text = subprocess.run(
                ["git", "-C", str(ROOT), "show", f"{ref}:lqrl/quantum/{name}"],
                capture_output=True,
                text=True,
                check=True,
            ).stdout
            (package / name).write_text(text.replace("lqrl.quantum", "lqrl_ref_quantum"))
    policy = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{ref}:lqrl/policies/quantum.py"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    (folder / "lqrl_ref_policy.py").write_text(policy.replace("lqrl.quantum", "lqrl_ref_quantum"))
    sys.path.insert(0, str(folder))
    return importlib.import_module("lqrl_ref_quantum")


# --- the circuit for every engine -------------------------------------------------------------


class Paper:
    """One circuit (n qubits, L layers, CNOT ring, R_y(pi tanh x) encoding, <Z_0>) with fixed
    weights, for every engine."""

    def __init__(self, n_qubits: int = 3, n_layers: int = 2) -> None:
        self.n, self.layers = n_qubits, n_layers
        gen = torch.Generator().manual_seed(0)
        self.weights = (torch.rand(n_layers, n_qubits, 3, generator=gen) * 2 - 1) * math.pi
        self.pairs = circuit.CircuitSpec(n_qubits, n_layers).cnot_pairs

    def lqrl(self, module: object = None, **kwargs: object) -> VQC:
        vqc = (VQC if module is None else module.VQC)(self.n, self.layers, **kwargs)
        with torch.no_grad():
            vqc.weights.copy_(self.weights)
        return vqc

    def inputs(self, batch: int) -> torch.Tensor:
        return torch.randn(batch, self.n, generator=torch.Generator().manual_seed(1))


def lqrl_case(vqc: VQC, x: torch.Tensor) -> tuple[Case, Case]:
    def forward() -> None:
        with torch.no_grad():
            vqc(x)

    def gradient() -> None:
        vqc.zero_grad()
        vqc(x).sum().backward()

    return forward, gradient


def pennylane_case(paper: Paper, x: torch.Tensor, device: str, diff: str) -> tuple[Case, Case]:
    import pennylane as qml

    dev = qml.device(device, wires=paper.n)
    interface = "torch" if device == "default.qubit" else "autograd"
    n, layers, pairs = paper.n, paper.layers, paper.pairs

    def body(x: object, w: object) -> object:
        phi = (math.pi * torch.tanh(x)) if interface == "torch" else math.pi * np.tanh(x)
        for q in range(n):
            qml.RY(phi[..., q], wires=q)
        for layer in range(layers):
            for q in range(n):
                qml.RX(w[layer, q, 0], wires=q)
                qml.RY(w[layer, q, 1], wires=q)
                qml.RZ(w[layer, q, 2], wires=q)
            for control, target in pairs:
                qml.CNOT(wires=[control, target])
        return qml.expval(qml.PauliZ(0))

    node = qml.qnode(dev, interface=interface, diff_method=diff)(body)
    if interface == "torch":
        w0 = paper.weights.double()

        def forward() -> object:
            with torch.no_grad():
                return node(x.double(), w0)

        def gradient() -> None:
            w = w0.clone().requires_grad_()
            torch.sum(node(x.double(), w)).backward()

        return forward, gradient
    xs = x.double().numpy()
    w_np = qml.numpy.array(paper.weights.double().numpy(), requires_grad=True)

    def forward_np() -> object:
        return np.array([node(row, w_np) for row in xs])

    def cost(w: object) -> object:
        return sum(node(row, w) for row in xs)

    grad = qml.grad(cost)

    def gradient_np() -> None:
        grad(w_np)

    return forward_np, gradient_np


def qulacs_case(paper: Paper, x: torch.Tensor) -> tuple[Case, Case]:
    from qulacs import Observable, ParametricQuantumCircuit, QuantumState

    n, w = paper.n, paper.weights.double().numpy()
    circ = ParametricQuantumCircuit(n)
    # qulacs rotates by exp(+i theta P / 2): every angle enters negated.
    for q in range(n):
        circ.add_parametric_RY_gate(q, 0.0)
    for layer in range(paper.layers):
        for q in range(n):
            circ.add_parametric_RX_gate(q, -w[layer, q, 0])
            circ.add_parametric_RY_gate(q, -w[layer, q, 1])
            circ.add_parametric_RZ_gate(q, -w[layer, q, 2])
        for control, target in paper.pairs:
            circ.add_CNOT_gate(control, target)
    obs = Observable(n)
    obs.add_operator(1.0, "Z 0")
    phis = -math.pi * np.tanh(x.double().numpy())
    state = QuantumState(n)

    def bind(phi: np.ndarray) -> None:
        for q in range(n):
            circ.set_parameter(q, float(phi[q]))

    def forward() -> np.ndarray:
        out = np.empty(len(phis))
        for i, phi in enumerate(phis):
            bind(phi)
            state.set_zero_state()
            circ.update_quantum_state(state)
            out[i] = obs.get_expectation_value(state)
        return out

    def gradient() -> None:
        total = np.zeros(circ.get_parameter_count())
        for phi in phis:
            bind(phi)
            total += np.asarray(circ.backprop(obs))

    return forward, gradient


def aer_case(paper: Paper, x: torch.Tensor) -> Case:
    from qiskit import QuantumCircuit
    from qiskit.circuit import ParameterVector
    from qiskit.quantum_info import SparsePauliOp
    from qiskit_aer.primitives import EstimatorV2

    n = paper.n
    phi = ParameterVector("phi", n)
    qc = QuantumCircuit(n)
    for q in range(n):
        qc.ry(phi[q], q)
    w = paper.weights.double().numpy()
    for layer in range(paper.layers):
        for q in range(n):
            qc.rx(w[layer, q, 0], q)
            qc.ry(w[layer, q, 1], q)
            qc.rz(w[layer, q, 2], q)
        for control, target in paper.pairs:
            qc.cx(control, target)
    label = "I" * (n - 1) + "Z"  # qubit 0 is the least significant in Qiskit's labels
    estimator = EstimatorV2(options={"backend_options": {"method": "statevector"}})
    values = math.pi * np.tanh(x.double().numpy())
    observable = SparsePauliOp(label)

    def forward() -> np.ndarray:
        result = estimator.run([(qc, observable, values)], precision=0.0).result()
        return np.asarray(result[0].data.evs)

    return forward


def peers(
    paper: Paper, x: torch.Tensor, with_aer: bool = True
) -> dict[str, tuple[Case, Case | None]]:
    """The peers installed, each checked against lqrl's <Z> to 1e-6 first."""
    reference = paper.lqrl(dtype=torch.complex128)
    with torch.no_grad():
        expected = reference(x.double()).numpy()
    found: dict[str, tuple[Case, Case | None]] = {}
    makers: list[tuple[str, Callable[[], tuple[Case, Case | None]]]] = [
        ("PennyLane default.qubit", lambda: pennylane_case(paper, x, "default.qubit", "backprop")),
        (
            "PennyLane lightning.qubit",
            lambda: pennylane_case(paper, x, "lightning.qubit", "adjoint"),
        ),
        ("qulacs", lambda: qulacs_case(paper, x)),
    ]
    if with_aer:
        makers.append(("Qiskit Aer", lambda: (aer_case(paper, x), None)))
    for name, make in makers:
        try:
            forward, gradient = make()
        except ImportError:
            continue
        got = np.asarray(forward(), dtype=np.float64).reshape(-1)
        gap = float(np.abs(got - expected).max())
        if gap > 1e-6:
            raise AssertionError(f"{name} disagrees with lqrl by {gap:.1e}")
        found[name] = (forward, gradient)
    return found


# --- the paper circuit's table ------------------------------------------------------------------


def table(args: argparse.Namespace, ref: object) -> str:
    rows = []
    for batch in args.batches:
        paper = Paper()
        x = paper.inputs(batch)
        cases: dict[str, Case] = {}
        for method in ("autograd", "param-shift", "finite-diff"):
            for label, fuse in (("default", None), ("gates", False)):
                f, g = lqrl_case(paper.lqrl(diff_method=method, fuse=fuse), x)
                cases[f"lqrl {method} ({label}) fwd"], cases[f"lqrl {method} ({label}) grad"] = f, g
            f, g = lqrl_case(paper.lqrl(ref, diff_method=method), x)
            cases[f"main {method} fwd"], cases[f"main {method} grad"] = f, g
        for name, (f, g) in peers(paper, x, with_aer=batch <= 4096).items():
            if batch > 64 and name == "PennyLane lightning.qubit":
                continue  # a Python loop of qnodes: minutes at this batch
            cases[f"{name} fwd"] = f
            if g is not None:
                cases[f"{name} grad"] = g
        t = interleaved(cases, args.budget, args.rounds)
        names = sorted(
            {k.rsplit(" ", 1)[0] for k in t}, key=lambda k: list(cases).index(k + " fwd")
        )
        base = t["lqrl autograd (default) fwd"], t["lqrl autograd (default) grad"]
        for name in names:
            fwd, grad = t[f"{name} fwd"], t.get(f"{name} grad")
            rows.append(
                f"| {batch} | {name} | {fwd * 1e3:.4f} | {fwd / base[0]:.2f}x | "
                + (f"{grad * 1e3:.4f} | {grad / base[1]:.2f}x |" if grad else "- | - |")
            )
            print(rows[-1], flush=True)
    return (
        "| batch | engine | forward ms | vs lqrl default | fwd+grad ms | vs lqrl default |\n"
        "|---:|---|---:|---:|---:|---:|\n" + "\n".join(rows) + "\n"
    )


# --- the targets --------------------------------------------------------------------------------


def _reference_onnx(ref: str) -> object:
    """lqrl/export/onnx.py of git revision `ref` as a module (it reads today's forms)."""
    text = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{ref}:lqrl/export/onnx.py"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    path = Path(tempfile.mkdtemp(prefix="lqrl-ref-onnx-")) / "lqrl_ref_onnx.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("lqrl_ref_onnx", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _default_policy() -> tuple[object, object]:
    from lqrl.config import Config
    from lqrl.experiment import Experiment

    experiment = Experiment(Config())
    return experiment, experiment.policy(generator=torch.Generator().manual_seed(0))


def _c_per_call(policy: object) -> float:
    """Seconds per call of the exported C policy, timed in C over 10^6 calls (no Python)."""
    from lqrl.export import export

    folder = Path(tempfile.mkdtemp(prefix="lqrl-c-"))
    (folder / "policy.c").write_bytes(export(policy, "c"))
    (folder / "main.c").write_text(
        "#include <stdio.h>\n#include <time.h>\n"
        "double lqrl_policy(const double x[3]);\n"
        "int main(void) {\n"
        "    static double xs[1024][3]; double sink = 0.0;\n"
        "    for (int i = 0; i < 1024; ++i) { xs[i][0] = (i % 61) - 30.0;"
        " xs[i][1] = (i % 21) - 10.0; xs[i][2] = 5.0 + (i % 31); }\n"
        "    struct timespec a, b; clock_gettime(CLOCK_MONOTONIC, &a);\n"
        "    for (long k = 0; k < 1000000; ++k) sink += lqrl_policy(xs[k & 1023]);\n"
        "    clock_gettime(CLOCK_MONOTONIC, &b);\n"
        '    printf("%.6e %g\\n", ((b.tv_sec - a.tv_sec) + 1e-9 * (b.tv_nsec - a.tv_nsec))'
        " / 1e6, sink);\n    return 0;\n}\n"
    )
    exe = folder / "bench"
    subprocess.run(
        ["gcc", "-O2", "-o", str(exe), str(folder / "main.c"), str(folder / "policy.c"), "-lm"],
        check=True,
    )
    runs = [float(subprocess.run([str(exe)], capture_output=True, text=True).stdout.split()[0])]
    runs += [float(subprocess.run([str(exe)], capture_output=True, text=True).stdout.split()[0])]
    runs += [float(subprocess.run([str(exe)], capture_output=True, text=True).stdout.split()[0])]
    return statistics.median(runs)


def targets(args: argparse.Namespace, ref: object) -> str:
    lines = []

    def report(text: str) -> None:
        lines.append(f"- {text}")
        print(lines[-1], flush=True)

    # Batch 1 and 4096 on the paper circuit.
    paper = Paper()
    one, big = paper.inputs(1), paper.inputs(4096)
    new, old = paper.lqrl(), paper.lqrl(ref)
    new_ps, old_ps = (
        paper.lqrl(diff_method="param-shift"),
        paper.lqrl(ref, diff_method="param-shift"),
    )
    cases: dict[str, Case] = {}
    for label, module, x in (
        ("new", new, one),
        ("main", old, one),
        ("new", new, big),
        ("main", old, big),
    ):
        f, g = lqrl_case(module, x)
        cases[f"{label} fwd {x.shape[0]}"], cases[f"{label} grad {x.shape[0]}"] = f, g
    for label, module in (("new", new_ps), ("main", old_ps)):
        f, g = lqrl_case(module, one)
        cases[f"{label} ps grad 1"] = g
    # The weights moved before every call (an update per call): the lean path rebuilds G.
    values = (paper.weights, paper.weights + 1e-3)
    for label, module in (("new", paper.lqrl()), ("main", paper.lqrl(ref))):
        _, g = lqrl_case(module, one)

        def moved(m: VQC = module, g: Case = g, flip: list[int] = [0]) -> None:  # noqa: B006
            flip[0] ^= 1
            with torch.no_grad():
                m.weights.copy_(values[flip[0]])
            g()

        cases[f"{label} moved grad 1"] = moved
    try:
        q_fwd, q_grad = qulacs_case(paper, one)
        cases["qulacs fwd 1"], cases["qulacs grad 1"] = q_fwd, q_grad
    except ImportError:
        pass
    _, policy = _default_policy()
    try:
        import onnxruntime

        from lqrl.export import export, policy_form

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        session = onnxruntime.InferenceSession(
            export(policy, "onnx"), options, providers=["CPUExecutionProvider"]
        )
        state = np.array([[0.5, -0.2, 20.0]])
        cases["onnxruntime policy 1"] = lambda: session.run(None, {"x": state})
        # The same input and output buffers every call, as an embedded caller keeps them.
        binding = session.io_binding()
        binding.bind_cpu_input("x", state)
        binding.bind_output("u")
        cases["onnxruntime bound 1"] = lambda: session.run_with_iobinding(binding)
        old_graph = _reference_onnx(args.ref).to_onnx(policy_form(policy))
        old_session = onnxruntime.InferenceSession(
            old_graph, options, providers=["CPUExecutionProvider"]
        )
        cases["onnxruntime main 1"] = lambda: old_session.run(None, {"x": state})
    except ImportError:
        pass
    state_t = torch.tensor([[0.5, -0.2, 20.0]])

    def torch_policy() -> None:
        with torch.no_grad():
            policy(state_t)

    cases["torch policy 1"] = torch_policy
    t = interleaved(cases, args.budget, args.rounds)
    us = 1e6
    report(
        f"batch 1 forward: {t['new fwd 1'] * us:.1f} us (target <= 25 us; main "
        f"{t['main fwd 1'] * us:.1f} us"
        + (f", qulacs {t['qulacs fwd 1'] * us:.1f} us)" if "qulacs fwd 1" in t else ")")
    )
    report(
        f"batch 1 forward + gradient: autograd {t['new grad 1'] * 1e3:.3f} ms, parameter-shift "
        f"{t['new ps grad 1'] * 1e3:.3f} ms (target <= 0.2 ms; main {t['main grad 1'] * 1e3:.3f} "
        f"and {t['main ps grad 1'] * 1e3:.3f} ms"
        + (f", qulacs {t['qulacs grad 1'] * 1e3:.3f} ms)" if "qulacs grad 1" in t else ")")
        + f"; with the weights moved before every call {t['new moved grad 1'] * 1e3:.3f} ms "
        f"(main {t['main moved grad 1'] * 1e3:.3f} ms)"
    )
    report(
        f"the default policy u = pi(x) at batch 1 in torch: {t['torch policy 1'] * us:.1f} us"
        + (
            f"; exported, in onnxruntime: {t['onnxruntime policy 1'] * us:.1f} us (target <= 20 us;"
            f" main's graph {t['onnxruntime main 1'] * us:.1f} us; with bound buffers "
            f"{t['onnxruntime bound 1'] * us:.1f} us)"
            if "onnxruntime policy 1" in t
            else ""
        )
    )
    try:
        report(f"exported C policy: {_c_per_call(policy) * 1e9:.0f} ns per call (target <= 1 us)")
    except (OSError, subprocess.CalledProcessError) as err:
        report(f"exported C policy: not timed ({err})")
    report(
        f"batch 4096 forward: {t['new fwd 4096'] * 1e3:.3f} ms against main's "
        f"{t['main fwd 4096'] * 1e3:.3f} ms: {t['main fwd 4096'] / t['new fwd 4096']:.1f}x "
        "(target >= 2x)"
    )
    # Parameter shift against autograd at batch 4096, 2 and 6 layers.
    cases = {}
    for layers in (2, 6):
        deep = Paper(3, layers)
        x = deep.inputs(4096)
        for method in ("autograd", "param-shift"):
            cases[f"{method} {layers}"] = lqrl_case(deep.lqrl(diff_method=method), x)[1]
            cases[f"main {method} {layers}"] = lqrl_case(deep.lqrl(ref, diff_method=method), x)[1]
    t = interleaved(cases, args.budget, args.rounds)
    for layers in (2, 6):
        ps, ad = t[f"param-shift {layers}"], t[f"autograd {layers}"]
        report(
            f"batch 4096, {layers} layers, forward + gradient: parameter-shift {ps * 1e3:.2f} ms, "
            f"autograd {ad * 1e3:.2f} ms: {ps / ad:.2f}x (target <= 2x; main "
            f"{t[f'main param-shift {layers}'] / t[f'main autograd {layers}']:.1f}x)"
        )
    # Six qubits at batch 4096: the default path against the best peer.
    six = Paper(6, 2)
    x = six.inputs(4096)
    cases = {}
    for label, fuse in (("default", None), ("gates", False)):
        f, g = lqrl_case(six.lqrl(fuse=fuse), x)
        cases[f"lqrl {label} fwd"], cases[f"lqrl {label} grad"] = f, g
    cases["main fwd"], cases["main grad"] = lqrl_case(six.lqrl(ref), x)
    found = peers(six, x)
    for name, (f, g) in found.items():
        if name == "PennyLane lightning.qubit":
            continue  # a Python loop of 4096 qnodes
        cases[f"{name} fwd"] = f
        if g is not None:
            cases[f"{name} grad"] = g
    t = interleaved(cases, args.budget, max(3, args.rounds // 2))
    for kind, what in (("fwd", "forward"), ("grad", "forward + gradient")):
        peer = {
            k[: -len(kind) - 1]: v
            for k, v in t.items()
            if k.endswith(kind) and "lqrl" not in k and "main" not in k
        }
        if peer:
            best = min(peer, key=peer.get)
            mine = t[f"lqrl default {kind}"]
            report(
                f"6 qubits, 2 layers, batch 4096, {what}: lqrl {mine * 1e3:.2f} ms, best peer "
                f"{best} {peer[best] * 1e3:.2f} ms: {peer[best] / mine:.0f}x "
                f"(target >= 20x; gate by gate {t[f'lqrl gates {kind}'] * 1e3:.2f} ms, main "
                f"{t[f'main {kind}'] * 1e3:.2f} ms)"
            )
    lines += rollout_cost(args)
    return "\n".join(lines) + "\n"


def rollout_cost(args: argparse.Namespace) -> list[str]:
    """The default agent's policy bound for a rollout on the paper scenario (600 steps) without
    a gradient, per step, against the same policy class of the reference revision."""
    import lqrl_ref_policy  # written by load_reference

    from lqrl.envs.rollout import rollout

    experiment, policy = _default_policy()
    old = lqrl_ref_policy.QuantumPolicy(
        policy.u_min,
        policy.u_max,
        experiment.config.policy.input_scale,
        encoding_scale=experiment.config.policy.encoding_scale,
        overshoot=policy.overshoot,
    )
    old.set_theta(policy.theta())
    lines = []
    for batch in (1, 64):
        x0, lead = experiment.evaluation.draw(
            batch, torch.Generator().manual_seed(0), torch.float32
        )

        def run(p: object, x0: torch.Tensor = x0, lead: object = lead) -> None:
            with torch.no_grad():
                rollout(p, experiment.plant, x0, lead)

        def step(bound: object, x0: torch.Tensor = x0) -> None:
            with torch.no_grad():
                bound(x0)

        new_bound, old_bound = policy.bound(), old.bound()
        cases: dict[str, Case] = {
            "new": lambda: run(policy),
            "main": lambda: run(old),
            "step new": lambda b=new_bound: step(b),
            "step main": lambda b=old_bound: step(b),
        }
        t = interleaved(cases, args.budget * 2, args.rounds)
        steps = lead.steps
        lines.append(
            f"- rollout of the default policy, batch {batch}, paper scenario ({steps} steps, no "
            f"gradient): {t['new'] / steps * 1e6:.1f} us per step against main's "
            f"{t['main'] / steps * 1e6:.1f} us ({t['main'] / t['new']:.2f}x); the policy's share "
            f"{t['step new'] * 1e6:.1f} us against {t['step main'] * 1e6:.1f} us "
            f"({t['step main'] / t['step new']:.2f}x)"
        )
        print(lines[-1], flush=True)
    return lines


# --- the fusion rule ----------------------------------------------------------------------------

QUBITS = tuple(range(1, 11))
LAYERS = (1, 2, 4, 8, 12)
BATCHES = (1, 64, 4096)


def _fusion_cases(paper: Paper, batch: int) -> dict[str, Case]:
    """One forward of each evaluator without a gradient: gate by gate, fused with its
    observable built in the call ("fused-cold", what a call with a gradient pays) and cached,
    and the closed form cached."""
    spec = circuit.CircuitSpec(paper.n, paper.layers)
    x, w = paper.inputs(batch), paper.weights
    phi = paper.lqrl(fuse=False).encode(x)
    fused = circuit.Fused(spec)
    observable = fused.observable(w)
    form = circuit.harmonics(spec, w.double())
    freqs = (math.pi * form.frequencies.T).float().contiguous()
    amps, phases = form.amplitudes.float(), form.phases.float()

    def gates() -> None:
        with torch.no_grad():
            circuit.expval_gates(spec, phi, w)

    def cold() -> None:
        with torch.no_grad():
            fused(phi, w)

    def warm() -> None:
        with torch.no_grad():
            t = torch.tanh(x)
            fused.contract(observable, circuit.product_state(spec, (0.5 * math.pi) * t))

    def closed() -> None:
        circuit.harmonic_expval(torch.tanh(x), freqs, amps, phases)

    return {"gates": gates, "fused-cold": cold, "fused": warm, "closed": closed}


def fusion_grid(args: argparse.Namespace) -> str:
    from scipy.optimize import nnls

    measured: dict[tuple[str, int, int, int], float] = {}
    for n in QUBITS:
        for layers in LAYERS:
            paper = Paper(n, layers)
            cases: dict[str, Case] = {}
            for batch in BATCHES:
                for path, fn in _fusion_cases(paper, batch).items():
                    cases[f"{path} {batch}"] = fn
            heavy = n >= 9 and layers >= 8
            t = interleaved(cases, args.budget / (4 if heavy else 1), 3 if heavy else args.rounds)
            for key, value in t.items():
                path, batch = key.rsplit(" ", 1)
                measured[(path, n, layers, int(batch))] = value
            print(
                f"{n} qubits, {layers} layers: "
                + ", ".join(f"{k} {v * 1e3:.3f} ms" for k, v in t.items()),
                flush=True,
            )
    fitted: dict[str, list[float]] = {}
    for path, model, cached in (
        ("gates", "gates", False),
        ("fused-cold", "fused", False),
        ("fused", "fused", True),
        ("closed", "closed", True),
    ):
        keys = [k for k in measured if k[0] == path]
        a = np.array([fusion.features(model, k[1], k[2], k[3], cached) for k in keys])
        y = np.array([measured[k] for k in keys])
        keep = a.any(0)
        coef = np.zeros(a.shape[1])
        coef[keep], _ = nnls(a[:, keep] / y[:, None], np.ones(len(y)))
        fitted[path] = coef.tolist()
    fused_coef = [
        max(fitted["fused-cold"][0], fitted["fused"][0]),
        fitted["fused-cold"][1],
        fitted["fused-cold"][2],
        fitted["fused"][3],
    ]
    coefficients = {"gates": fitted["gates"], "fused": fused_coef, "closed": fitted["closed"]}
    print(
        "COEFFICIENTS = "
        + repr({k: [float(f"{c:.3g}") for c in v] for k, v in coefficients.items()})
    )
    fusion.COEFFICIENTS.update(coefficients)
    fusion.choose.cache_clear()
    rows, hits, total, regrets = [], 0, 0, []
    for n in QUBITS:
        for layers in LAYERS:
            for batch in BATCHES:
                for inference in (False, True):
                    options = {"gates": measured[("gates", n, layers, batch)]}
                    options["fused"] = measured[
                        ("fused" if inference else "fused-cold", n, layers, batch)
                    ]
                    if inference:
                        options["closed"] = measured[("closed", n, layers, batch)]
                    pick = fusion.choose(n, layers, batch, inference)
                    best = min(options, key=options.get)
                    total += 1
                    hits += pick == best
                    regrets.append(options[pick] / options[best])
            rows.append(
                f"| {n} | {layers} | "
                + " | ".join(
                    f"{measured[('gates', n, layers, b)] * 1e3:.3f} / "
                    f"{measured[('fused-cold', n, layers, b)] * 1e3:.3f} / "
                    f"{measured[('fused', n, layers, b)] * 1e3:.3f} / "
                    f"{measured[('closed', n, layers, b)] * 1e3:.3f} | "
                    f"{fusion.choose(n, layers, b, False)}, {fusion.choose(n, layers, b, True)}"
                    for b in BATCHES
                )
                + " |"
            )
    summary = (
        f"The rule picks the measured fastest in {hits} of {total} cases (with and without a "
        f"gradient); where it does not, the pick is {max(regrets):.2f}x the fastest at worst "
        f"and {statistics.median([r for r in regrets if r > 1] or [1.0]):.2f}x at the median.\n"
    )
    header = (
        "| qubits | layers | "
        + " | ".join(
            f"batch {b}: gates / fused / fused cached / closed ms | pick (grad, inference)"
            for b in BATCHES
        )
        + " |\n|---:|---:|"
        + "---|---|" * len(BATCHES)
        + "\n"
    )
    return header + "\n".join(rows) + "\n\n" + summary


# --- the lean path's limit ------------------------------------------------------------------------

LEAN_QUBITS = (1, 2, 3, 4, 5, 6)
LEAN_BATCHES = (1, 2, 4, 8, 16, 32, 64, 128, 256)


def lean_grid(args: argparse.Namespace) -> str:
    """The small-batch closed form (`lqrl.quantum.lean`) against the torch paths it replaces, at
    2 layers, forward and forward + gradient, for every register and batch: the work
    batch x 3^n x rows (1 row without a gradient, 1 + 3 L n with) where it stops paying is
    `LEAN_MAX_WORK`."""
    from lqrl.quantum import lean

    limit = lean.LEAN_MAX_WORK
    rows, crossings = [], {False: [], True: []}
    for n in LEAN_QUBITS:
        paper = Paper(n, 2)
        cases: dict[str, Case] = {}
        for batch in LEAN_BATCHES:
            vqc = paper.lqrl()
            forward, gradient = lqrl_case(vqc, paper.inputs(batch))
            for label, work in (("lean", (10**12, 10**12)), ("torch", (0, 0))):

                def run(fn: Case = forward, work: tuple[int, int] = work) -> None:
                    lean.LEAN_MAX_WORK = work
                    fn()

                def grad(fn: Case = gradient, work: tuple[int, int] = work) -> None:
                    lean.LEAN_MAX_WORK = work
                    fn()

                cases[f"{label} fwd {batch}"], cases[f"{label} grad {batch}"] = run, grad
        t = interleaved(cases, args.budget * len(cases) / 8, args.rounds)
        lean.LEAN_MAX_WORK = limit
        for gradient in (False, True):
            kind = "grad" if gradient else "fwd"
            per_row = 3**n * (1 + 6 * n if gradient else 1)
            faster = [b for b in LEAN_BATCHES if t[f"lean {kind} {b}"] < t[f"torch {kind} {b}"]]
            last = max(faster, default=0)
            crossings[gradient].append(last * per_row)
            ratios = " / ".join(
                f"{t[f'torch {kind} {b}'] / t[f'lean {kind} {b}']:.2f}" for b in LEAN_BATCHES
            )
            rows.append(
                f"| {n} | {'fwd+grad' if gradient else 'forward'} | "
                f"{t[f'lean {kind} 1'] * 1e6:.1f} | {t[f'torch {kind} 1'] * 1e6:.1f} | {ratios} "
                f"| {last} |"
            )
            print(rows[-1], flush=True)
    header = (
        "| qubits | call | lean us, batch 1 | torch us, batch 1 | torch / lean at batch "
        + ", ".join(map(str, LEAN_BATCHES))
        + " | largest batch lean is faster |\n|---:|---|---:|---:|---|---:|\n"
    )
    work = sorted(w for ws in crossings.values() for w in ws if w)
    summary = (
        f"Largest work (batch x 3^n x rows) where the lean path was faster: {work}; "
        f"median {statistics.median(work) if work else 0}; LEAN_MAX_WORK = {limit}.\n"
    )
    return header + "\n".join(rows) + "\n\n" + summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--table", action="store_true", help="the paper circuit's table")
    parser.add_argument("--targets", action="store_true", help="the engine's targets")
    parser.add_argument("--fusion", action="store_true", help="the fusion rule's grid and fit")
    parser.add_argument("--lean", action="store_true", help="the small-batch path's limit")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 4096])
    parser.add_argument("--budget", type=float, default=0.6, help="seconds per case")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds")
    parser.add_argument("--ref", default="main", help="git revision of 'main' (before)")
    parser.add_argument("--out", help="also write the Markdown here")
    args = parser.parse_args()
    if not (args.table or args.targets or args.fusion or args.lean):
        args.table = args.targets = True
    torch.set_num_threads(1)
    ref = load_reference(args.ref)
    text = (
        f"torch {torch.__version__}, {torch.get_num_threads()} thread, "
        f"{platform.processor() or platform.machine()}; medians of {args.rounds} interleaved "
        "rounds\n\n"
    )
    if args.table:
        text += table(args, ref) + "\n"
    if args.targets:
        text += targets(args, ref) + "\n"
    if args.fusion:
        text += fusion_grid(args)
    if args.lean:
        text += lean_grid(args)
    print("\n" + text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
