"""`lqrl export`: the trained policy as ONNX (run by onnxruntime), one C file (compiled with the
system's C compiler and called through ctypes) and JSON, each the policy's function to 1e-6 on
10^5 states of the verifier's box, and inside the bounds the verifier proves over its cells."""

import ctypes
import json
import shutil
import subprocess

import numpy as np
import pytest
import torch

from lqrl.cli import main
from lqrl.errors import InputError
from lqrl.export import (
    check,
    evaluate,
    export,
    from_dict,
    policy_form,
    reference,
    sample_states,
)
from lqrl.policies import QuantumPolicy
from lqrl.quantum import NoiseModel

pytestmark = pytest.mark.usefixtures("one_thread")

KINDS = ["quantum", "mlp"]


@pytest.fixture(scope="module")
def states() -> np.ndarray:
    return sample_states(100_000)


def _compiled(policy, tmp_path) -> ctypes.CDLL:
    compiler = shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        pytest.skip("no C compiler")
    source = tmp_path / "policy.c"
    source.write_bytes(export(policy, "c"))
    library = tmp_path / "policy.so"
    flags = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-shared", "-fPIC"]
    subprocess.run([compiler, *flags, "-o", str(library), str(source), "-lm"], check=True)
    lib = ctypes.CDLL(str(library))
    lib.lqrl_policy.restype = ctypes.c_double
    lib.lqrl_policy.argtypes = [ctypes.POINTER(ctypes.c_double)]
    return lib


def _batch(lib: ctypes.CDLL):
    def run(x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        u = np.empty(len(x))
        lib.lqrl_policy_batch(
            x.ctypes.data_as(ctypes.c_void_p), u.ctypes.data_as(ctypes.c_void_p), len(x)
        )
        return u

    return run


@pytest.mark.parametrize("kind", KINDS)
def test_every_format_is_the_trained_policy(kind, default_agents, states, tmp_path):
    policy, _ = default_agents[kind]
    expected = reference(policy, states)
    assert np.ptp(expected) > 1.0  # a policy that does something over the box
    runs = {"json": lambda x: evaluate(from_dict(json.loads(export(policy, "json"))), x)}
    lib = _compiled(policy, tmp_path)
    runs["c"] = _batch(lib)
    ort = pytest.importorskip("onnxruntime")
    session = ort.InferenceSession(export(policy, "onnx"), providers=["CPUExecutionProvider"])
    runs["onnx"] = lambda x: session.run(None, {"x": x})[0]
    for fmt, run in runs.items():
        got = run(states)
        assert got.shape == expected.shape and got.dtype == np.float64, fmt
        assert float(np.abs(got - expected).max()) < 1e-6, fmt
    # One call of the scalar entry point, and the policy in its own (float32) arithmetic.
    state = (ctypes.c_double * 3)(1.5, -0.5, 22.0)
    with torch.no_grad():
        own = float(policy(torch.tensor([[1.5, -0.5, 22.0]])))
    assert abs(lib.lqrl_policy(state) - own) < 1e-5


@pytest.mark.parametrize("kind", KINDS)
def test_the_certificate_bounds_the_exported_function(kind, default_agents, tmp_path):
    """The C function's outputs at states of every cell of the verifier's box lie within the
    enclosure `lqrl verify` proves over that cell, and match the policy."""
    policy, _ = default_agents[kind]
    gap, outside = check(policy, _batch(_compiled(policy, tmp_path)), samples=10_000)
    assert gap < 1e-6 and outside == 0.0


def test_a_wrong_coefficient_is_caught(default_agents, states):
    policy, _ = default_agents["quantum"]
    data = json.loads(export(policy, "json"))
    data["amplitudes"][1] += 1e-3
    gap, _ = check(policy, lambda x: evaluate(from_dict(data), x), samples=10_000)
    assert gap > 1e-5


def test_the_export_command(default_agents, tmp_path, capsys):
    run = default_agents["runs"] / "quantum"
    out = tmp_path / "policy.json"
    assert main(["export", "--agent", str(run), "--format", "json", "--out", str(out)]) == 0
    policy, _ = default_agents["quantum"]
    assert from_dict(json.loads(out.read_text())) == from_dict(json.loads(export(policy, "json")))
    assert "no shield" in capsys.readouterr().err
    before = out.read_bytes()
    assert main(["export", "--agent", str(run), "--format", "c", "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err and out.read_bytes() == before
    argv = ["export", "--agent", str(run), "--format", "c", "--out", str(run / "policy.c")]
    assert main(argv) == 2 and not (run / "policy.c").exists()
    assert main(["export", "--agent", str(tmp_path), "--format", "c"]) == 2


def test_what_cannot_be_exported_is_refused():
    noisy = QuantumPolicy(-3.0, 2.0, noise=NoiseModel(depolarizing=0.01))
    with pytest.raises(InputError, match="under noise"):
        policy_form(noisy)
    with pytest.raises(InputError, match="not an lqrl policy export"):
        from_dict({"format": "other"})
    with pytest.raises(InputError, match="format must be one of"):
        export(QuantumPolicy(-3.0, 2.0), "xml")
