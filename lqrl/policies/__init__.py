"""Learned policies: the quantum policy of the paper (eq. 14-15) and a classical MLP, both
behind one flat parameter vector theta (`base`)."""

from lqrl.policies.base import LearnedPolicy, RowBatched, exact_circuit
from lqrl.policies.mlp import MLPPolicy
from lqrl.policies.quantum import QuantumPolicy

__all__ = ["LearnedPolicy", "MLPPolicy", "QuantumPolicy", "RowBatched", "exact_circuit"]
