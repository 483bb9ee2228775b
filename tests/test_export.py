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


def test_the_export_command_carries_the_shield_its_config_deploys(default_agents, tmp_path, capsys):
    from lqrl.agents import load_checkpoint
    from lqrl.config import Config, apply_overrides

    run = default_agents["runs"] / "quantum"
    out = tmp_path / "controller.json"
    # The fixture trains the embedded default, whose shield is off: nothing to carry.
    assert main(["export", "--agent", str(run), "--format", "json", "--shield"]) == 2
    err = capsys.readouterr().err
    assert "deploys no shield" in err and len(err.strip().splitlines()) == 1
    checkpoint = load_checkpoint(run / "agent.pt")
    shielded = apply_overrides(
        Config.model_validate(checkpoint.config), ["lyapunov.shield.enabled=true"]
    )
    policy, _ = default_agents["quantum"]
    agent = tmp_path / "shielded" / "agent.pt"
    agent.parent.mkdir()
    saved = checkpoint.model_copy(update={"config": shielded.model_dump(mode="json")})
    torch.save(saved.model_dump(), agent)
    argv = ["export", "--agent", str(agent), "--format", "json", "--shield", "--out", str(out)]
    assert main(argv) == 0
    assert "with the deployed robust shield" in capsys.readouterr().err
    data = json.loads(out.read_text())
    assert data["shield"] == json.loads(export(policy, "json", shield=_deployed_shield()))["shield"]
    onnx = ["export", "--agent", str(agent), "--format", "onnx", "--shield"]
    assert main([*onnx, "--out", str(tmp_path / "p.onnx")]) == 2
    assert "C and JSON only" in capsys.readouterr().err
    assert not (tmp_path / "p.onnx").exists()


def test_what_cannot_be_exported_is_refused():
    noisy = QuantumPolicy(-3.0, 2.0, noise=NoiseModel(depolarizing=0.01))
    with pytest.raises(InputError, match="under noise"):
        policy_form(noisy)
    with pytest.raises(InputError, match="not an lqrl policy export"):
        from_dict({"format": "other"})
    with pytest.raises(InputError, match="format must be one of"):
        export(QuantumPolicy(-3.0, 2.0), "xml")


def _deployed_shield():
    from lqrl.config import Config
    from lqrl.config.overrides import apply_overrides
    from lqrl.export import deployed_shield

    config = Config()
    shielded = apply_overrides(config, ["lyapunov.shield.enabled=true"])
    assert deployed_shield(config) is None  # off in the embedded default: nothing to export
    shield = deployed_shield(shielded)
    assert shield is not None and shield.robust and shield.queue > 0
    return shield


def _memory_type(queue: int):
    class Memory(ctypes.Structure):
        _fields_ = [("queue", ctypes.c_double * max(queue, 1)), ("bound", ctypes.c_double)]

    return Memory


def _shield_states(shield, count: int, seed: int):
    """States of the verifier's box, commands in the comfort range, queues of commands the
    shield can issue and bounds within the actuator's reach: most of them searched."""
    rng = np.random.default_rng(seed)
    x = sample_states(count, seed=seed)
    u = rng.uniform(shield.u_min, shield.u_max, count)
    queue = rng.uniform(-shield.ego_decel, shield.u_max, (count, shield.queue))
    act = shield.plant.actuator
    bound = rng.uniform(act.a_min, act.a_max, count)
    return x, u, queue, bound


def _lqrl_shield(shield, x, u, queue, bound):
    from types import SimpleNamespace

    memory = SimpleNamespace(queue=torch.from_numpy(queue), bound=torch.from_numpy(bound))
    out = shield.project(
        torch.from_numpy(x), torch.from_numpy(u), torch.zeros(len(u), dtype=torch.float64), memory
    )
    return out.u.numpy(), out.bound.numpy(), out.feasible.numpy()


def test_the_exported_shield_is_lqrls_shield(default_agents, tmp_path):
    """C (compiled, called per state) and JSON (its numpy procedure) against `Shield.project`
    in float64 on 20000 sampled states and memories, about half of them searched."""
    from lqrl.export import shield_from_dict

    shield = _deployed_shield()
    policy, _ = default_agents["quantum"]
    x, u, queue, bound = _shield_states(shield, 20_000, seed=3)
    expected_u, expected_bound, expected_ok = _lqrl_shield(shield, x, u, queue, bound)
    assert 0.2 < float(np.mean(expected_u != u)) < 0.8  # the search is exercised
    data = json.loads(export(policy, "json", shield=shield))
    assert from_dict(data) == from_dict(json.loads(export(policy, "json")))
    form = shield_from_dict(data["shield"])
    got_u, got_bound, got_ok = form.apply(x, u, queue, bound)
    assert np.abs(got_u - expected_u).max() < 1e-6
    assert np.abs(got_bound - expected_bound).max() < 1e-6 and (got_ok == expected_ok).all()
    compiler = shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        pytest.skip("no C compiler")
    source = tmp_path / "controller.c"
    source.write_bytes(export(policy, "c", shield=shield))
    library = tmp_path / "controller.so"
    flags = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-shared", "-fPIC"]
    subprocess.run([compiler, *flags, "-o", str(library), str(source), "-lm"], check=True)
    lib = ctypes.CDLL(str(library))
    memory_type = _memory_type(shield.queue)
    lib.lqrl_shield.restype = ctypes.c_double
    lib.lqrl_shield.argtypes = [
        ctypes.POINTER(ctypes.c_double),
        ctypes.c_double,
        ctypes.POINTER(memory_type),
        ctypes.POINTER(ctypes.c_double),
        ctypes.POINTER(ctypes.c_int),
    ]
    c_u, c_bound, c_ok = np.empty(len(u)), np.empty(len(u)), np.empty(len(u), dtype=bool)
    nxt, ok = ctypes.c_double(), ctypes.c_int()
    for i in range(len(u)):
        memory = memory_type((ctypes.c_double * max(shield.queue, 1))(*queue[i]), bound[i])
        state = (ctypes.c_double * 3)(*x[i])
        c_u[i] = lib.lqrl_shield(state, u[i], ctypes.byref(memory), ctypes.byref(nxt), ok)
        c_bound[i], c_ok[i] = nxt.value, bool(ok.value)
    assert np.abs(c_u - expected_u).max() < 1e-6
    assert np.abs(c_bound - expected_bound).max() < 1e-6 and (c_ok == expected_ok).all()

    # The controller's own memory along a run: the policy, the shield, the queue and the bound
    # moved on by C, against lqrl's shield fed the same memory by hand.
    lib.lqrl_controller_step.restype = ctypes.c_double
    lib.lqrl_controller_step.argtypes = [
        ctypes.POINTER(ctypes.c_double),
        ctypes.POINTER(memory_type),
    ]
    memory = memory_type()
    queue_now, bound_now = np.zeros((1, shield.queue)), np.zeros(1)
    path = sample_states(400, seed=5)
    path[:, 0] = np.linspace(20.0, -30.0, len(path))  # closing in: the shield acts
    issued = []
    for row in path:
        c = lib.lqrl_controller_step((ctypes.c_double * 3)(*row), ctypes.byref(memory))
        wanted = reference(policy, row[None])
        safe, bound_now, _ = _lqrl_shield(shield, row[None], wanted, queue_now, bound_now)
        queue_now = np.concatenate((safe[:, None], queue_now[:, :-1]), axis=1)
        issued.append((c, float(safe[0])))
        assert abs(memory.bound - float(bound_now[0])) < 1e-6
        assert np.abs(np.asarray(memory.queue[: shield.queue]) - queue_now[0]).max() < 1e-6
    issued = np.asarray(issued)
    assert np.abs(issued[:, 0] - issued[:, 1]).max() < 1e-6
    assert (issued[:, 1] < shield.u_min).any()  # some emergency braking along the way


def test_a_shield_that_is_not_exported_is_refused(default_agents):
    from dataclasses import replace

    shield = _deployed_shield()
    policy, _ = default_agents["quantum"]
    with pytest.raises(InputError, match="C and JSON only"):
        export(policy, "onnx", shield=shield)
    with pytest.raises(InputError, match="decrease"):
        export(policy, "c", shield=replace(shield, decrease=True))
