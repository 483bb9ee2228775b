"""A trained policy as a self-contained artefact a vehicle computer runs without Python or torch.

`lqrl export --agent DIR --format onnx|c|json` writes the policy u = pi(x) (the encoding, the
circuit's closed form or the MLP, eq. 15's head and the clip to the plant's limits) as an ONNX
model (`onnx`), one C99 file needing only libm (`c`) or its coefficients as JSON (`json`), each
the same function as the policy (tests/test_export.py: to 1e-6 on 10^5 states of the verifier's
box, compiled C and onnxruntime included). The safety shield is not part of the artefact.

The certificate of `lqrl verify` is a statement about the policy's function over a state box,
proved from the circuit's closed form (`lqrl.verify.enclosure`); the exported function is that
closed form evaluated, so the certificate is the artefact's: `check` measures it, the
artefact's outputs at states of the verifier's cells against the bounds the verifier proves
over each cell.
"""

from __future__ import annotations

import json
from collections.abc import Callable

import numpy as np
import torch

from lqrl.errors import InputError
from lqrl.export.c import to_c
from lqrl.export.form import (
    FORMAT,
    Head,
    MLPForm,
    PolicyForm,
    QuantumForm,
    as_dict,
    evaluate,
    from_dict,
    policy_form,
)
from lqrl.export.onnx import to_onnx
from lqrl.policies import LearnedPolicy
from lqrl.verify import DEFAULT_BOX, Box, ClosedLoop

__all__ = [
    "FORMAT",
    "FORMATS",
    "Head",
    "MLPForm",
    "PolicyForm",
    "QuantumForm",
    "as_dict",
    "check",
    "evaluate",
    "export",
    "from_dict",
    "policy_form",
    "reference",
    "sample_states",
    "to_c",
    "to_onnx",
]

FORMATS = {"onnx": ".onnx", "c": ".c", "json": ".json"}
"""Export formats and their file suffixes."""


def export(policy: LearnedPolicy, fmt: str, source: str = "") -> bytes:
    """The artefact of `fmt` (`FORMATS`) for a trained policy, as the bytes of its file."""
    form = policy_form(policy)
    if fmt == "onnx":
        return to_onnx(form, source)
    if fmt == "c":
        return to_c(form, source).encode()
    if fmt == "json":
        return (json.dumps(as_dict(form), indent=1) + "\n").encode()
    raise InputError(f"export format must be one of {', '.join(FORMATS)}, got {fmt!r}")


def sample_states(count: int, box: Box = DEFAULT_BOX, seed: int = 0) -> np.ndarray:
    """`count` states [count, 3] drawn uniformly from the box (seeded)."""
    gen = torch.Generator().manual_seed(seed)
    lo, hi = box.bounds()
    x = lo + (hi - lo) * torch.rand(count, 3, generator=gen, dtype=torch.float64)
    return x.numpy()


def reference(policy: LearnedPolicy, x: np.ndarray) -> np.ndarray:
    """The policy's own u at states x [N, 3], as its float64 copy computes it (the verifier's
    convention), by its reference path (gate by gate for the circuit)."""
    import copy

    twin = copy.deepcopy(policy).double()
    vqc = getattr(twin, "vqc", None)
    if vqc is not None:
        vqc.fuse = False
    with torch.no_grad():
        return twin(torch.from_numpy(np.asarray(x, dtype=np.float64))).numpy()


def check(
    policy: LearnedPolicy,
    artefact: Callable[[np.ndarray], np.ndarray],
    box: Box = DEFAULT_BOX,
    samples: int = 100_000,
    cells: int = 8,
    seed: int = 0,
) -> tuple[float, float]:
    """How far an artefact's function (states [N, 3] -> u [N]) is from the policy and from the
    verifier's bounds: (max |u_artefact - u_policy| over `samples` states of the box, the
    largest excursion of the artefact's u outside the closed loop's enclosure, over 16 states in
    each of cells^3 cells of the box). Both are 0 up to round-off for a faithful artefact."""
    x = sample_states(samples, box, seed)
    gap = float(np.max(np.abs(artefact(x) - reference(policy, x))))
    lo, hi = box.bounds()
    edges = [
        torch.linspace(float(lo[i]), float(hi[i]), cells + 1, dtype=torch.float64) for i in range(3)
    ]
    grid = torch.cartesian_prod(*(torch.arange(cells) for _ in range(3)))
    cell_lo = torch.stack([edges[i][grid[:, i]] for i in range(3)], -1)
    cell_hi = torch.stack([edges[i][grid[:, i] + 1] for i in range(3)], -1)
    u_lo, u_hi = ClosedLoop.build(policy, policy.u_min, policy.u_max)(cell_lo, cell_hi)
    gen = torch.Generator().manual_seed(seed + 1)
    inside = torch.rand(grid.shape[0], 16, 3, generator=gen, dtype=torch.float64)
    points = cell_lo[:, None] + (cell_hi - cell_lo)[:, None] * inside
    u = torch.from_numpy(artefact(points.reshape(-1, 3).numpy())).reshape(grid.shape[0], 16)
    outside = torch.maximum(u_lo[:, None] - u, u - u_hi[:, None]).clamp_min(0.0)
    return gap, float(outside.max())
