"""Qiskit Aer as an independent backend: every circuit run as exported OpenQASM, with shots.

`AerBackend` evaluates a batch of bound circuits the way a device would be driven: each row's
circuit is written as OpenQASM 2.0 with a measurement of the readout wire
(`lqrl.quantum.to_qasm`), parsed by qiskit, and all rows of one call are run as one job on
`AerSimulator` with `shots` shots, the noise as an Aer `NoiseModel` (`NoiseModel.to_aer`, with
the readout error as Aer's readout error on the measurement), and a simulator seed drawn from a
torch.Generator, so a run is reproducible. The estimate is (n0 - n1) / shots. It shares no code
with lqrl's engines past the QASM text, which is what makes it a check of them; it is slow (a
job per control step) and meant for validation. Needs qiskit and qiskit-aer.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from lqrl.errors import InputError
from lqrl.quantum.circuit import CircuitSpec
from lqrl.quantum.noise import NoiseModel
from lqrl.quantum.qasm import to_qasm

__all__ = ["AerBackend"]


class AerBackend:
    """(phi [*b, R, n], weights [*b', L, n, 3]) -> N-shot estimates of <Z> [*o] on Aer."""

    def __init__(
        self,
        spec: CircuitSpec,
        shots: int,
        noise: NoiseModel | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        try:
            from qiskit import qasm2
            from qiskit_aer import AerSimulator
            from qiskit_aer import noise as aer_noise
        except ImportError:
            raise InputError(
                "execution.backend=aer needs qiskit and qiskit-aer: pip install 'lqrl[hardware]'"
            ) from None
        self.spec, self.shots, self.generator = spec, shots, generator
        self.spent = 0
        self._loads = qasm2.loads
        model: Any = None
        if noise is not None:
            model = noise.to_aer()
            if noise.readout:
                q = noise.readout
                error = aer_noise.ReadoutError([[1.0 - q, q], [q, 1.0 - q]])
                model.add_readout_error(error, [spec.readout])
        self._simulator = AerSimulator(noise_model=model)

    def __call__(self, phi: Tensor, weights: Tensor) -> Tensor:
        batch = torch.broadcast_shapes(phi.shape[:-2], weights.shape[:-3])
        phis = phi.expand(*batch, *phi.shape[-2:]).reshape(-1, *phi.shape[-2:])
        ws = weights.expand(*batch, *weights.shape[-3:]).reshape(-1, *weights.shape[-3:])
        circuits = [
            self._loads(to_qasm(self.spec, p, w, measure=True))
            for p, w in zip(phis, ws, strict=True)
        ]
        seed = int(torch.randint(0, 2**31 - 1, (), generator=self.generator))
        result = self._simulator.run(circuits, shots=self.shots, seed_simulator=seed).result()
        zeros = [result.get_counts(i).get("0", 0) for i in range(len(circuits))]
        self.spent += self.shots * len(circuits)
        n0 = torch.tensor(zeros, dtype=phi.dtype, device=phi.device)
        return (2.0 * n0 / self.shots - 1.0).reshape(batch)
