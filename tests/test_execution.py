"""The circuit under noise in the closed loop: `execution.noise` in the config and `--noise`
on the command line reach training, simulation and comparison, and verify refuses them."""

import json

import pytest
import torch

from lqrl.agents import load_agent
from lqrl.cli import main
from lqrl.config import Config, apply_overrides, update_config
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.quantum import NoiseModel
from lqrl.train import train
from tests.helpers import IDEAL_PATH

pytestmark = pytest.mark.usefixtures("one_thread")

NOISY = {"execution": {"noise": {"depolarizing": 0.05, "readout": 0.02}}}


def test_noise_section_is_validated():
    cfg = update_config(Config(), NOISY)
    assert Experiment(cfg).noise == NoiseModel(depolarizing=0.05, readout=0.02)
    assert Experiment(Config()).noise is None
    exact = update_config(Config(), {"execution": {"noise": {"depolarizing": 0.0}}})
    assert Experiment(exact).noise is None
    with pytest.raises(InputError, match="depolarizing") as err:
        update_config(Config(), {"execution": {"noise": {"depolarizing": 1.5}}})
    assert "\n" not in str(err.value)
    with pytest.raises(InputError, match="bitflip"):
        apply_overrides(Config(), ['execution.noise={"bitflip": 0.1}'])


def test_executed_runs_a_quantum_policy_under_noise_and_leaves_the_rest():
    exact = Experiment(Config())
    noisy = Experiment(update_config(Config(), NOISY))
    policy = exact.policy(dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    run = noisy.executed(policy)
    assert run is not policy and policy.vqc.noise is None and run.vqc.noise == noisy.noise
    x = torch.tensor([[-4.0, -1.0, 20.0], [3.0, 2.0, 25.0]], dtype=torch.float64)
    with torch.no_grad():
        assert not torch.allclose(run(x), policy(x))
        torch.testing.assert_close(exact.executed(run)(x), policy(x), rtol=0, atol=0)
    lqr = noisy.controller("lqr")
    assert noisy.executed(lqr) is lqr


def test_training_under_noise(tmp_path):
    short = ["train.episodes=2", "train.batch=4", "train.duration=1.0"]
    cfg = apply_overrides(update_config(Config(), NOISY), short)
    result = train(cfg, tmp_path / "noisy", progress=False)
    assert result.policy.vqc.noise == NoiseModel(depolarizing=0.05, readout=0.02)
    policy, saved = load_agent(tmp_path / "noisy")
    assert saved.execution == cfg.execution and policy.vqc.noise == result.policy.vqc.noise
    plain = train(apply_overrides(Config(), short), tmp_path / "exact", progress=False)
    assert not torch.equal(plain.policy.theta(), result.policy.theta())


def test_noise_on_the_command_line(ideal_agents, tmp_path, capsys):
    """On the ideal plant, whose exact circuit has a certificate and a noisy one none."""
    agent = ideal_agents["runs"] / "quantum"
    out = tmp_path / "sim"
    args = ["simulate", "--agent", str(agent), "--no-video", "--duration", "5", "--out", str(out)]
    assert main([*args, "--noise", "depolarizing=0.05,readout=0.02"]) == 0
    recorded = json.loads((out / "config.json").read_text())["execution"]["noise"]
    assert recorded["depolarizing"] == 0.05 and recorded["readout"] == 0.02
    cmp = tmp_path / "cmp"
    rows = ["--agents", str(agent), "--scenarios", "paper", "--shield", "off", "--duration", "5"]
    rows += ["--config", IDEAL_PATH]
    code = main(["compare", *rows, "--noise", "depolarizing=0.05", "--out", str(cmp)])
    assert code == 0
    table = (cmp / "comparison.md").read_text()
    assert _rho_cell(table, "[noise depolarizing=0.05]") == "n/a"  # none for a noisy circuit
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        main([*args, "--noise", "depolarizing=2"])
    assert stop.value.code == 2
    assert "expected a probability in [0, 1]" in capsys.readouterr().err
    code = main(["verify", "--agent", str(agent), "--set", NOISY_SET])
    err = capsys.readouterr().err
    assert code == 2 and "the certificate is for the exact circuit" in err


NOISY_SET = 'execution.noise={"depolarizing": 0.05}'


def test_shots_section_and_executed_copy():
    cfg = apply_overrides(Config(), ["execution.shots=200", "execution.seed=3"])
    experiment = Experiment(cfg)
    assert experiment.execution_text == "200 shots"
    policy = Experiment(Config()).policy(dtype=torch.float64)
    run = experiment.executed(policy)
    assert run.vqc.shots.shots == 200 and policy.vqc.shots is None
    x = torch.tensor([[-0.3, 0.1, 20.0], [0.2, -0.2, 25.0]], dtype=torch.float64)  # unsaturated
    with torch.no_grad():
        # A fresh copy draws the same shots: the stream starts at execution.seed each time.
        assert torch.equal(experiment.executed(policy)(x), experiment.executed(policy)(x))
        assert not torch.equal(run(x), policy(x))
    for bad in ("execution.shots=0", "execution.shots=1.5", "execution.shots=10000000000"):
        with pytest.raises(InputError, match=r"execution\.shots") as err:
            apply_overrides(Config(), [bad])
        assert "\n" not in str(err.value)


def _rho_cell(table: str, marker: str) -> str:
    """The "verified rho" cell of the comparison row whose controller carries `marker`."""
    lines = table.splitlines()
    column = [c.strip() for c in lines[0].split("|")].index("verified rho")
    row = next(line for line in lines if marker in line)
    return [c.strip() for c in row.split("|")][column]


def test_training_under_shots_counts_them(tmp_path):
    short = ["train.episodes=2", "train.batch=4", "train.duration=1.0", "execution.shots=100"]
    ps = train(apply_overrides(Config(), [*short, "train.grad=param-shift"]), tmp_path / "ps")
    log = ps.log
    assert list(log["shots"]) == [100 * e for e in log["circuit_evals"]]
    spsa = ["train.grad=fd", "train.fd_mode=spsa", "train.spsa_samples=2"]
    fd = train(apply_overrides(Config(), [*short, *spsa]), tmp_path / "fd", progress=False)
    assert list(fd.log["shots"]) == [100 * e for e in fd.log["circuit_evals"]]
    loaded, saved = load_agent(tmp_path / "ps")
    assert saved.execution.shots == 100 and loaded.vqc.shots is None  # execution, not policy
    exact = train(apply_overrides(Config(), short[:3]), tmp_path / "exact", progress=False)
    assert list(exact.log["shots"]) == [0, 0]
    # The log's region term is the exact circuit's under shots too: at the first episode (the
    # same theta and states) it equals an exact run's, which reads it off J: to round-off, the
    # two sum the same terms by different kernels (a sampled term would differ by ~1/sqrt(100)).
    exact_ps = apply_overrides(Config(), [*short[:3], "train.grad=param-shift"])
    first = train(exact_ps, tmp_path / "ps-exact", progress=False).log["L_region"][0]
    assert first > 0 and log["L_region"][0] == pytest.approx(first, rel=1e-12)
    with pytest.raises(InputError, match="autograd cannot differentiate a sampled"):
        train(apply_overrides(Config(), short), tmp_path / "refused", progress=False)
    assert not (tmp_path / "refused").exists()


def test_shots_on_the_command_line(ideal_agents, tmp_path, capsys):
    agent = ideal_agents["runs"] / "quantum"
    out = tmp_path / "sim"
    args = ["simulate", "--agent", str(agent), "--no-video", "--duration", "5", "--out", str(out)]
    assert main([*args, "--shots", "100"]) == 0
    first = (out / "simulation_log.csv").read_bytes()
    assert json.loads((out / "config.json").read_text())["execution"]["shots"] == 100
    assert main([*args, "--shots", "100", "--overwrite"]) == 0
    assert (out / "simulation_log.csv").read_bytes() == first  # seeded: byte for byte
    assert main([*args, "--shots", "exact", "--overwrite"]) == 0
    assert (out / "simulation_log.csv").read_bytes() != first
    cmp = tmp_path / "cmp"
    rows = ["--agents", str(agent), "--scenarios", "paper", "--shield", "off", "--duration", "5"]
    rows += ["--config", IDEAL_PATH]
    assert main(["compare", *rows, "--shots", "100", "--out", str(cmp)]) == 0
    table = (cmp / "comparison.md").read_text()
    assert _rho_cell(table, "[100 shots]") == "n/a"
    capsys.readouterr()
    for bad in ("0", "-5", "ten", "1e3"):
        with pytest.raises(SystemExit) as stop:
            main([*args, "--shots", bad])
        assert stop.value.code == 2
        err = capsys.readouterr().err.strip()
        assert "--shots: must be an integer in [1, 1e+09] or exact" in err and "\n" not in err
    assert main(["train", "--shots", "10", "--episodes", "1", "--out", str(tmp_path / "t")]) == 2
    assert "autograd cannot differentiate" in capsys.readouterr().err
    assert main(["gradcheck", "--set", "execution.shots=10"]) == 2
    assert "gradcheck compares the exact gradients" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()
