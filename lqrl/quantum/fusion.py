"""Which evaluator a circuit without re-uploading runs on: a rule fitted to measurements.

Three evaluators give the same <Z> (tests/quantum/test_circuit.py):

- "gates": the statevector gate by gate (`circuit.expval_gates`), about L n gates of 2^n work per
  input;
- "fused": the fused observable M = U^H Z U (`circuit.Fused`), built from the weights with L
  dense 2^n x 2^n products, then one quadratic form of 4^n per input;
- "closed": the closed form, (3^n + 1) / 2 cosines per input (`circuit.harmonics`), its
  coefficients computed once from M while the weights do not change (inference only: a
  gradient needs M itself).

The fused observable and the closed form are cached while the weights do not change
(`lqrl.quantum.VQC`), so a call that records no gradient pays their build only when the weights
moved. Each evaluator's time per call is modelled as a non-negative combination of its cost
terms (`FEATURES`); `COEFFICIENTS` are fitted by non-negative least squares on relative error
to the forward times `python benchmarks/bench_quantum.py --fusion` measured on this project's
2-core machine (one thread, 1 to 10 qubits, 1 to 12 layers, batches 1, 64 and 4096; the
"Fusion rule" table of docs/results/circuit-benchmark.md), and the rule picks the evaluator
of least predicted time. Only the ratio between evaluators matters, so the fit carries to a
faster or slower machine of the same kind.
"""

from __future__ import annotations

import math
from functools import lru_cache

FUSE_MAX_QUBITS = 10
"""The largest register measured (`COEFFICIENTS`): above it the rule does not extrapolate into
building a 4^n-entry observable (its cost grows as 8^n), and runs gate by gate."""

EVALUATORS = ("gates", "fused", "closed")


def features(path: str, n_qubits: int, n_layers: int, batch: int, cached: bool) -> list[float]:
    """The cost terms of one call: a constant (the torch calls), the gates or layers built, and
    the arithmetic per input and per build (module docstring). `cached`: the fused observable
    or closed form is already built (a call without a gradient, weights unchanged)."""
    n, layers, b = n_qubits, n_layers, batch
    if path == "gates":
        return [1.0, layers * n, b * layers * n * 2.0**n]
    if path == "fused":
        build = [0.0, 0.0] if cached else [layers * n, layers * 8.0**n]
        return [1.0, *build, b * 4.0**n]
    if path == "closed":
        return [1.0, b * n * 3.0**n]
    raise ValueError(f"evaluator must be one of {EVALUATORS}, got {path!r}")


COEFFICIENTS: dict[str, list[float]] = {
    "gates": [3.26e-4, 8.81e-4, 4.25e-8],
    "fused": [6.83e-4, 1.73e-5, 3.14e-10, 1.18e-10],
    "closed": [3.02e-5, 3.61e-10],
}
"""Seconds per unit of each term of `features`, by evaluator (module docstring)."""


def predicted(path: str, n_qubits: int, n_layers: int, batch: int, cached: bool) -> float:
    """The modelled seconds of one forward call on `path`."""
    terms = features(path, n_qubits, n_layers, batch, cached)
    return math.fsum(c * t for c, t in zip(COEFFICIENTS[path], terms, strict=True))


@lru_cache(maxsize=4096)
def choose(n_qubits: int, n_layers: int, batch: int, inference: bool) -> str:
    """The evaluator of least predicted time for a circuit without re-uploading or noise.

    `inference`: the call records no gradient and the weights are the module's own (so the
    fused observable and the closed form are cached and "closed" is open to it)."""
    candidates = ["gates"]
    if n_qubits <= FUSE_MAX_QUBITS:
        candidates += ["fused", "closed"] if inference else ["fused"]
    return min(candidates, key=lambda p: predicted(p, n_qubits, n_layers, max(batch, 1), inference))
