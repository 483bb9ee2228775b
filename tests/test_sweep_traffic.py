"""`lqrl sweep` of traffic runs: a spec's `traffic` section (`lqrl traffic`'s options) with
traffic.FIELD in its search, each trial one `run_traffic` of every seed on a local Ray, reruns
that skip finished trials, and traffic specs refused before Ray starts."""

import json
import math
from pathlib import Path

import pandas as pd
import pytest

from lqrl import sweep as sweep_module
from lqrl.cli import main
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.sim.traffic import FIGURES, run_traffic
from lqrl.sweep import TRAFFIC_FIGURES, load_spec, plan, run_sweep

RING = {"network": "ring", "engine": "sumo", "duration": 10.0}


def _spec(tmp_path: Path, **fields) -> str:
    spec = {
        "name": "tiny-ring",
        "description": "Two controllers on the ring, two seeds.",
        "traffic": RING,
        "grid": {"traffic.controlled": ["lqr:2", "pi:2"]},
        "seeds": "0:2",
        **fields,
    }
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    return str(path)


def _no_ray(monkeypatch) -> None:
    def no_ray(address):
        raise AssertionError("Ray started")

    monkeypatch.setattr(sweep_module, "_start_ray", no_ray)


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def test_the_figures_are_lqrl_traffics() -> None:
    assert TRAFFIC_FIGURES == FIGURES


def test_a_traffic_sweep_on_local_ray_is_run_traffic_and_a_rerun_skips_all(
    tmp_path, monkeypatch, capsys
) -> None:
    """Two SUMO ring trials of two seeds on a local Ray: sweep.csv holds, per trial and seed,
    the figures `run_traffic` gives for the same setup run here; sweep.md ranks them by
    speed_std (the traffic default); a rerun starts no Ray and writes the same sweep.csv."""
    pytest.importorskip("libsumo")
    pytest.importorskip("ray")
    spec, out = _spec(tmp_path), tmp_path / "sweep"
    assert main(["sweep", spec, "--out", str(out)]) == 0, capsys.readouterr().err
    assert "ran 2 trial(s), skipped 0 finished" in capsys.readouterr().out
    members = pd.read_csv(out / "sweep.csv")
    assert list(members.columns) == ["trial", "traffic.controlled", "seed", *FIGURES]
    assert len(members) == 4
    for trial in plan(*load_spec(spec)):
        here = run_traffic(
            Experiment(trial.config), trial.setup, [], tmp_path / trial.key, progress=False
        )
        on_ray = members[members["trial"] == trial.key]
        assert on_ray["traffic.controlled"].tolist() == [trial.values["traffic.controlled"]] * 2
        assert on_ray["seed"].tolist() == [0, 1]
        for row, direct in zip(on_ray.to_dict("records"), here.rows, strict=True):
            assert all(_same(row[f], float(direct[f])) for f in FIGURES), (row, direct)
        assert all(r["mean_speed"] > 0 and r["min_gap_controlled"] > 0 for r in here.rows)
    ranked = json.loads((out / "sweep.json").read_text())
    assert ranked["metric"] == "speed_std" and ranked["traffic"]["duration"] == 10.0
    text = (out / "sweep.md").read_text()
    lines = [
        line for line in text.splitlines() if line.startswith("| 1 ") or line.startswith("| 2 ")
    ]
    by_trial = members.groupby("traffic.controlled")["speed_std"].mean()
    best = '"lqr:2"' if by_trial["lqr:2"] <= by_trial["pi:2"] else '"pi:2"'
    assert len(lines) == 2 and f"traffic.controlled={best}" in lines[0]
    assert "ranked by speed_std (lower is better)" in text and "throughput [veh/h]" in text
    assert (out / "sweep.png").stat().st_size > 1000

    _no_ray(monkeypatch)
    before = (out / "sweep.csv").read_bytes()
    again = run_sweep(spec, out)
    assert (again.ran, again.skipped) == (0, 2)
    assert (out / "sweep.csv").read_bytes() == before


def test_another_traffic_specs_sweep_keeps_the_trials_both_share(tmp_path, monkeypatch) -> None:
    """Trials run here (lqrl's ring engine, no Ray) make a finished sweep; a second spec of one
    of them, with --overwrite, keeps that trial's run and removes the other one's."""
    _no_ray(monkeypatch)
    first = _spec(tmp_path, traffic={**RING, "engine": "lqrl"})
    out = tmp_path / "sweep"
    trials = plan(*load_spec(first))
    for trial in trials:
        run_traffic(
            Experiment(trial.config), trial.setup, [], out / "trials" / trial.key, progress=False
        )
    (out / "lqrl-run.json").write_text(json.dumps({"kind": "sweep", "entries": ["trials"]}))
    result = run_sweep(first, out)
    assert (result.ran, result.skipped) == (0, 2)
    second = tmp_path / "second.json"
    spec = json.loads(Path(first).read_text())
    second.write_text(
        json.dumps({**spec, "name": "other", "grid": {"traffic.controlled": ["pi:2"]}})
    )
    assert main(["sweep", str(second), "--out", str(out), "--overwrite"]) == 0
    kept = [t.key for t in trials if t.values["traffic.controlled"] == "pi:2"]
    assert sorted(p.name for p in (out / "trials").iterdir()) == kept
    table = pd.read_csv(out / "sweep.csv")
    assert set(table["trial"]) == set(kept) and len(table) == 2


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"traffic": {**RING, "netwrk": "ring"}}, "traffic.netwrk: unknown field"),
        ({"grid": {"traffic.colour": ["red"]}}, "traffic.colour: unknown traffic field"),
        ({"grid": {"traffic.controlled": ["lqr:0"]}}, "a count must be an integer >= 1"),
        ({"grid": {"traffic.controlled": ["warp:1"]}}, "unknown controller 'warp'"),
        ({"grid": {"traffic.controlled": ["lqr:30"]}}, "30 vehicles asked, 22 free"),
        ({"grid": {"traffic.duration": [10.0, -1.0]}}, "traffic.duration: Input should be"),
        ({"traffic": {**RING, "agents": ["runs/none"]}}, "runs/none: no such run"),
        ({"grid": {"traffic.controlled": ["agent:1"]}}, "names agent number 1; no --agent"),
        ({"traffic": {**RING, "warmup": 10.0}}, "warmup 10 must be shorter than duration"),
        ({"traffic": {**RING, "network": "my.net.xml", "routes": "my.rou.xml"}}, "no such network"),
        ({"traffic": {**RING, "engine": "lqrl", "shield": True}}, "engine lqrl runs the ring"),
        ({"metric": "rmse_z"}, "metric: 'rmse_z' is not a figure of a traffic sweep"),
        (
            {"traffic": None, "metric": "speed_std", "grid": {"train.lr": [0.1]}},
            "metric: 'speed_std' is not a figure of a training sweep",
        ),
        ({"traffic": None}, "traffic.controlled: a training sweep has no traffic section"),
    ],
)
def test_a_bad_traffic_spec_is_one_line_exit_2_before_ray_starts(
    tmp_path, capsys, monkeypatch, fields, message
) -> None:
    _no_ray(monkeypatch)
    out = tmp_path / "out"
    code = main(["sweep", _spec(tmp_path, **fields), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err, err
    assert not out.exists()


def test_the_example_spec_plans_thirteen_ring_trials_of_three_seeds() -> None:
    spec, root = load_spec(
        Path(__file__).resolve().parents[1] / "configs/sweeps/ring-penetration.json"
    )
    trials = plan(spec, root)
    assert spec.metric == "speed_std" and len(trials) == 13
    assert {t.setup.controlled for t in trials} == {None} | {
        f"{name}:{count}" for name in ("lqr", "pi", "followerstopper") for count in range(1, 5)
    }
    assert all(t.setup.seeds == (0, 1, 2) and t.setup.engine == "sumo" for t in trials)


def test_a_random_search_draws_traffic_fields_and_config_fields(tmp_path) -> None:
    space = {
        "traffic.ring_vehicles": {"choice": [20, 22]},
        "traffic.perturbation": {"uniform": [0.5, 1.5]},
        "plant.dt": {"choice": [0.05, 0.1]},
    }
    spec = _spec(tmp_path, grid=None, random={"samples": 4, "seed": 1, "space": space})
    trials = plan(*load_spec(spec))
    assert [t.key for t in trials] == [t.key for t in plan(*load_spec(spec))]
    for t in trials:
        assert t.setup.ring.vehicles == t.values["traffic.ring_vehicles"] in (20, 22)
        assert t.setup.ring.perturbation == t.values["traffic.perturbation"]
        assert 0.5 <= t.setup.ring.perturbation <= 1.5
        assert t.config.plant.dt == t.values["plant.dt"] and t.setup.controlled is None


def test_a_traffic_trial_drives_the_spec_s_agent_as_lqrl_traffic_does(tmp_path) -> None:
    """The Ray task's body (run here) loads the spec's agent as `lqrl traffic --agent` does;
    an agent trained on another plant than a trial's is refused before Ray."""
    from lqrl.compare import load_contenders
    from lqrl.config import apply_overrides, load_config
    from lqrl.train import train

    tiny = ["train.episodes=2", "train.duration=1.0", "train.batch=4"]
    cfg = apply_overrides(load_config(), tiny)
    train(cfg, tmp_path / "agent", progress=False)
    ring = {**RING, "engine": "lqrl", "agents": ["agent"]}
    spec = _spec(tmp_path, set=tiny, traffic=ring, grid={"traffic.controlled": ["agent:2"]})
    (trial,) = plan(*load_spec(spec))
    assert trial.agents == (str(tmp_path / "agent"),)
    config, folder = trial.config.model_dump(mode="json"), str(tmp_path / "task")
    sweep_module._traffic_trial(config, trial.setup, list(trial.agents), folder)
    experiment = Experiment(trial.config)
    (agent,) = load_contenders([tmp_path / "agent"])
    agents = [(agent.label, experiment.executed(agent.controller))]
    here = run_traffic(experiment, trial.setup, agents, tmp_path / "here", progress=False)
    task = json.loads((tmp_path / "task" / "traffic.json").read_text())["rows"]
    assert task == json.loads(json.dumps(here.rows)) and len(task) == 2
    wrong = _spec(tmp_path, set=tiny, traffic=ring, grid={"plant.dt": [0.1]})
    with pytest.raises(InputError, match=r"trained with plant\.dt = 0\.05, this traffic runs 0\.1"):
        plan(*load_spec(wrong))
