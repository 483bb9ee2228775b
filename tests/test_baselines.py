"""The native vector env against K single envs, the SB3 adapter, and a short SB3 run: trained,
saved, reloaded, run through simulate, compare and verify."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from lqrl.config import Config, update_config
from lqrl.envs import ACCEnv, ACCVectorEnv
from lqrl.experiment import Experiment
from tests.helpers import IDEAL_PATH

sb3 = pytest.importorskip("stable_baselines3")

pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64


def _experiment(scenario: str, duration: float | None = 3.0) -> Experiment:
    changes = {"scenario": {"name": scenario}}
    if duration is not None:
        changes["plant"] = {"duration": duration}
    return Experiment(update_config(Config(), changes))


@pytest.mark.parametrize(
    ("scenario", "duration"),
    [("paper", 3.0), ("cut-in", 3.0), ("emergency", 3.0), ("ngsim", None)],
)
def test_vector_env_is_k_single_envs(scenario, duration):
    """Same seeds, same actions: every observation, reward, termination and truncation equal,
    across several autoresets (and the replayed NGSIM leads, the cut-in events)."""
    experiment = _experiment(scenario, duration)
    k = 4
    vec = ACCVectorEnv(experiment.plant, experiment.evaluation, k)
    singles = [ACCEnv(experiment.plant, experiment.evaluation) for _ in range(k)]
    obs, _ = vec.reset(seed=7)
    expected = np.stack([env.reset(seed=7 + i)[0] for i, env in enumerate(singles)])
    np.testing.assert_array_equal(obs, expected)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(400 if duration else 1200):
        actions = rng.uniform(-1, 1, (k, 1)).astype(np.float32)
        obs, reward, terminated, truncated, info = vec.step(actions)
        for i, env in enumerate(singles):
            o, r, term, trunc, _ = env.step(actions[i])
            assert (r, term, trunc) == (reward[i], terminated[i], truncated[i])
            if term or trunc:
                ends += 1
                np.testing.assert_array_equal(info["final_obs"][i], o)
                o, _ = env.reset()
            np.testing.assert_array_equal(obs[i], o)
    assert ends >= k


def test_single_env_passes_gymnasium_and_sb3_checkers():
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = _experiment("paper").env()
    check_env(env, skip_render_check=True)
    sb3_check(env, warn=True)


def test_vector_env_api():
    experiment = _experiment("random")
    vec = gym.make_vec("lqrl/ACC-v0", num_envs=8, vectorization_mode="vector_entry_point")
    assert isinstance(vec, ACCVectorEnv) and vec.num_envs == 8
    # The training episodes: random starts, so the seed shows in the first observation.
    vec = experiment.vector_env(8, training=True)
    obs, _ = vec.reset(seed=3)
    assert obs.shape == (8, 3) and obs.dtype == np.float32 and vec.observation_space.contains(obs)
    again, _ = experiment.vector_env(8, training=True).reset(seed=3)
    np.testing.assert_array_equal(obs, again)
    assert not np.array_equal(obs, experiment.vector_env(8, training=True).reset(seed=4)[0])
    assert len({tuple(row) for row in obs}) == 8
    for _ in range(80):
        obs, reward, terminated, truncated, _ = vec.step(vec.action_space.sample())
        assert vec.observation_space.contains(obs)
        assert reward.shape == terminated.shape == truncated.shape == (8,)
    with pytest.raises(ValueError, match="expected 8 seeds"):
        vec.reset(seed=[1, 2])


def test_sb3_adapter_reports_terminal_observations():
    from lqrl.baselines.vec_env import SB3VecEnv

    experiment = _experiment("paper", 1.0)
    venv = SB3VecEnv(experiment.vector_env(3))
    venv.seed(5)
    first = venv.reset()
    np.testing.assert_array_equal(first, experiment.vector_env(3).reset(seed=5)[0])
    for _ in range(20):
        obs, reward, dones, infos = venv.step(np.zeros((3, 1), dtype=np.float32))
        assert reward.dtype == np.float32
    assert dones.all()
    for info in infos:
        assert info["TimeLimit.truncated"] is True
        assert info["terminal_observation"].shape == (3,)
    assert not np.array_equal(obs, infos[0]["terminal_observation"][None].repeat(3, 0))


EVAL_EVERY = 200
"""Env steps between the short SAC run's evaluations."""


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    """A short SAC run (2,400 env steps, 100 updates) written as `lqrl baseline` writes it."""
    from lqrl.baselines.train import train_baseline

    out = tmp_path_factory.mktemp("baseline") / "sac"
    cfg = update_config(Config(), {"train": {"duration": 3.0}})
    threads = torch.get_num_threads()
    try:
        result = train_baseline(
            cfg, "sac", 2400, out, seed=1, eval_every=EVAL_EVERY, progress=False
        )
    finally:
        torch.set_num_threads(threads)
    return out, result, cfg


def test_short_sac_run_saves_reloads_and_acts_the_same(sac_run):
    from lqrl.baselines import load_baseline

    out, result, cfg = sac_run
    names = {"model.zip", "obs_norm.json", "learning_curve.csv", "baseline.json", "config.json"}
    assert names <= {p.name for p in out.iterdir()}
    curve = result.curve
    # Evaluated at the first step (16 envs) past every 200 env steps once SAC begins learning
    # (learning_starts 2000), and at the end.
    assert curve["env_steps"].tolist() == [2000, 2208, 2400]
    assert (curve["wall_s"].diff().dropna() > 0).all()
    meta = json.loads((out / "baseline.json").read_text())
    assert meta["algo"] == "sac" and meta["env_steps"] == 2400 and meta["seed"] == 1
    policy, _, loaded_cfg = load_baseline(out)
    assert loaded_cfg == cfg
    g = torch.Generator().manual_seed(0)
    x = torch.rand(500, 3, generator=g, dtype=F64) * torch.tensor([40, 16, 30]) - torch.tensor(
        [20, 8, -5]
    )
    with torch.no_grad():
        u_trained, u_loaded = result.policy(x), policy(x)
    torch.testing.assert_close(u_loaded, u_trained, rtol=0, atol=0)
    # The controller is SB3's deterministic predict on the normalised observation, rescaled.
    action = policy.actions(x.numpy().astype(np.float32))[:, 0]
    u = cfg.plant.u_min + 0.5 * (action.astype(np.float64) + 1) * 6.0
    np.testing.assert_allclose(u_loaded.numpy(), u, rtol=0, atol=1e-6)
    assert float(u_loaded.std()) > 0.01  # it acts on the state


def test_same_seed_same_baseline(sac_run, tmp_path):
    from lqrl.baselines.train import train_baseline

    _, result, cfg = sac_run
    again = train_baseline(cfg, "sac", 2400, None, seed=1, eval_every=EVAL_EVERY, progress=False)
    columns = ["env_steps", "return", "rmse_z", "collisions"]
    assert again.curve[columns].equals(result.curve[columns])
    for a, b in zip(
        again.policy.network.parameters(), result.policy.network.parameters(), strict=True
    ):
        assert torch.equal(a, b)


def test_a_baseline_runs_through_simulate_compare_and_verify(sac_run, tmp_path, capsys):
    from lqrl.cli import main

    out, _, _ = sac_run
    sim = tmp_path / "sim"
    assert main(["simulate", "--agent", str(out), "--no-video", "--out", str(sim)]) == 0
    assert (sim / "simulation_log.csv").is_file()
    cmp = tmp_path / "cmp"
    args = ["--agents", str(out), "--scenarios", "paper", "--shield", "off", "--duration", "3"]
    code = main(["compare", *args, "--out", str(cmp)])
    assert code == 0
    table = (cmp / "comparison.md").read_text()
    assert "SAC (SB3, no Lyapunov) (sac)" in table
    capsys.readouterr()
    # Its certificate on (z, v_r, v_e) is the ideal plant's.
    assert main(["verify", "--agent", str(out), "--json", "--config", IDEAL_PATH]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["rows"][0]["controller"] == "SAC (SB3, no Lyapunov) (sac)"


def test_baseline_enclosure_holds_over_cells(sac_run):
    _, result, _ = sac_run
    policy = result.policy
    g = torch.Generator().manual_seed(2)
    for width in (0.05, 1.0, 10.0):
        lo = torch.rand(50, 3, generator=g, dtype=F64) * torch.tensor([50, 16, 25]) - torch.tensor(
            [25, 8, -5]
        )
        hi = lo + torch.tensor([width, width / 3, width])
        u_lo, u_hi = policy.enclose(lo, hi)
        x = lo[:, None] + (hi - lo)[:, None] * torch.rand(50, 400, 3, generator=g, dtype=F64)
        with torch.no_grad():
            u = policy(x.reshape(-1, 3)).reshape(50, 400)
        assert bool((u >= u_lo[:, None]).all() and (u <= u_hi[:, None]).all())


def test_bad_baseline_input_is_one_line(tmp_path, capsys, sac_run):
    from lqrl.cli import main

    with pytest.raises(SystemExit) as stop:
        main(["baseline", "--algo", "dqn"])
    assert stop.value.code == 2
    assert main(["baseline", "--algo", "ppo", "--steps", "10", "--out", str(tmp_path / "x")]) == 2
    assert "at least one step of the 64 environments" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    broken = tmp_path / "broken"
    broken.mkdir()
    out, _, _ = sac_run
    for name in ("baseline.json", "config.json", "obs_norm.json"):
        (broken / name).write_bytes((out / name).read_bytes())
    (broken / "model.zip").write_bytes(b"not a zip")
    code = main(["simulate", "--agent", str(broken), "--no-video", "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert code == 2 and "not a readable SAC model" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(("algo", "steps"), [("td3", 2400), ("ppo", 4096)])
def test_td3_and_ppo_train_save_and_reload(algo, steps, tmp_path):
    from lqrl.baselines import load_baseline
    from lqrl.baselines.train import train_baseline

    cfg = update_config(Config(), {"train": {"duration": 3.0}})
    result = train_baseline(cfg, algo, steps, tmp_path / algo, seed=0, eval_every=steps)
    policy, meta, _ = load_baseline(tmp_path / algo)
    assert meta["algo"] == algo
    x = torch.tensor([[-5.0, -2.0, 20.0], [0.0, 0.0, 20.0], [5.0, 2.0, 25.0]], dtype=F64)
    with torch.no_grad():
        torch.testing.assert_close(policy(x), result.policy(x), rtol=0, atol=0)
        u_lo, u_hi = policy.enclose(x - 0.5, x + 0.5)
        assert bool((u_lo <= policy(x)).all() and (policy(x) <= u_hi).all())


def test_a_model_zip_with_an_unknown_pickle_is_refused_unopened(sac_run, tmp_path):
    """Loading never unpickles what model.zip holds: an entry lqrl does not know is refused
    before SB3 sees the file."""
    import zipfile

    from lqrl.baselines import load_baseline
    from lqrl.errors import InputError

    out, _, _ = sac_run
    forged = tmp_path / "forged"
    forged.mkdir()
    for name in ("baseline.json", "config.json", "obs_norm.json"):
        (forged / name).write_bytes((out / name).read_bytes())
    with (
        zipfile.ZipFile(out / "model.zip") as src,
        zipfile.ZipFile(forged / "model.zip", "w") as dst,
    ):
        for item in src.infolist():
            payload = src.read(item)
            if item.filename == "data":
                data = json.loads(payload)
                data["payload"] = {":type:": "<class 'object'>", ":serialized:": "gAROLg=="}
                payload = json.dumps(data).encode()
            dst.writestr(item, payload)
    with pytest.raises(InputError, match="holds pickled payload, which lqrl does not unpickle"):
        load_baseline(forged)
