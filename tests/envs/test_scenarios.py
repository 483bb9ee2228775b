"""Lead scenarios: the registry, recorded NGSIM traffic, user CSVs and their refusals."""

import math

import numpy as np
import pandas as pd
import pytest
import torch

from lqrl.config import Config, apply_overrides
from lqrl.control import LQRController, MemorylessController
from lqrl.envs import SCENARIOS, load_recordings, ngsim_recordings, rollout
from lqrl.errors import InputError
from lqrl.experiment import Experiment


class _Brake(MemorylessController):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.full_like(x[..., 0], -3.0)


F64 = torch.float64


def _episodes(name: str, batch: int | None = 16, *extra: str):
    cfg = apply_overrides(Config(), [f"scenario.name={name}", *extra])
    return cfg, *Experiment(cfg).evaluation.draw(batch, dtype=F64)


def _draw(cfg: Config, batch: int | None):
    return Experiment(cfg).evaluation.draw(batch, dtype=F64)


def _rollout(controller, cfg: Config, x0, lead):
    return rollout(controller, Experiment(cfg).plant, x0, lead)


def _lqr(cfg: Config) -> LQRController:
    return LQRController(Experiment(cfg).lqr)


def test_paper_lead_is_eq_17() -> None:
    _, _, lead = _episodes("paper", 2)
    t = np.arange(600) * 0.05
    expected = 0.8 * np.sin(0.2 * t) - 0.5 * np.sin(0.05 * t)
    np.testing.assert_allclose(lead.a_l[:, 1].numpy(), expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_synthetic_scenarios_are_plausible_and_seeded(name: str) -> None:
    cfg, x0, lead = _episodes(name)
    assert lead.a_l.shape == (600, 16) and lead.v_l is None and bool(lead.valid.all())
    assert lead.a_l.abs().max().item() <= 9.0  # within what a car can do
    again_x0, again = _draw(cfg, 16)
    torch.testing.assert_close(again.a_l, lead.a_l)
    torch.testing.assert_close(again_x0, x0)
    other = _draw(apply_overrides(cfg, ["scenario.seed=1"]), 16)[1]
    if name in ("hard-brake", "random", "emergency", "cut-in"):
        assert not torch.equal(other.a_l, lead.a_l)
        assert not torch.equal(lead.a_l[:, 0], lead.a_l[:, 1])  # episodes differ


def test_hard_brake_stops_the_lead_within_the_configured_deceleration() -> None:
    cfg, x0, lead = _episodes("hard-brake", 64)
    decel = -lead.a_l.min(0).values
    assert decel.min().item() >= 3.0 and decel.max().item() <= 5.0
    stopped = _rollout(_Brake(), cfg, x0, lead)  # brakes at once: no collision, so nothing frozen
    assert not bool(stopped.collided.any())
    assert bool((stopped.v_l[-1] == 0).all())  # every lead has come to a stop and stays


def test_stop_and_go_reaches_a_stop_and_returns() -> None:
    cfg, x0, lead = _episodes("stop-and-go", 1, "plant.duration=32")
    traj = _rollout(_lqr(cfg), cfg, x0, lead)
    assert traj.v_l.min().item() < 0.05
    assert traj.v_l[-1, 0].item() > 19.0
    assert lead.a_l.abs().max().item() == pytest.approx(2.0, abs=1e-3)


def test_random_lead_respects_its_bound() -> None:
    _, _, lead = _episodes("random", 256, "scenario.random.a_max=1.2")
    assert lead.a_l.abs().max().item() <= 1.2
    assert lead.a_l.abs().max().item() > 0.8


def test_ngsim_profiles_replay_the_vendored_data() -> None:
    recs = ngsim_recordings()
    assert len(recs) == 11 and recs[0].profile_id == "i80_2121"
    cfg, x0, lead = _episodes("ngsim", None)
    assert lead.batch == 11 and lead.v_l is not None
    steps = lead.valid.sum(0)
    assert steps[0].item() == round(61.9 / 0.05)  # i80_2121: 620 samples, t = 0 .. 61.9 s
    assert lead.steps == steps.max().item()
    assert not bool(lead.valid.all())  # shorter profiles end early
    # Grid points every 0.1 s are the recorded samples themselves.
    np.testing.assert_allclose(lead.v_l[::2, 0][:621].numpy(), recs[0].v_l, atol=1e-12)
    torch.testing.assert_close(x0[:, 2], lead.v_l[0])
    assert bool((x0[:, :2] == 0).all())
    traj = _rollout(_lqr(cfg), cfg, x0, lead)
    assert not bool(traj.alive[steps[-1] :, -1].any())
    assert traj.reward[steps[-1] :, -1].abs().sum().item() == 0.0


def test_single_ngsim_profile_and_unknown_id() -> None:
    _, x0, lead = _episodes("ngsim:i80_793", None)
    assert lead.names == ("i80_793",) and lead.steps == round(46.1 / 0.05)
    assert x0[0, 2].item() == pytest.approx(10.0, abs=1.5)
    with pytest.raises(InputError, match=r"unknown NGSIM profile 'i80_1' \(profiles: i80_2121, "):
        _episodes("ngsim:i80_1", None)
    _, _, tiled = _episodes("ngsim:i80_793", 3)
    assert tiled.batch == 3
    with pytest.raises(InputError, match="multiple of the 11 recorded"):
        _episodes("ngsim", 5)


def test_unknown_scenario_name() -> None:
    with pytest.raises(InputError, match=r"unknown scenario 'brake' \(choose from paper, "):
        _episodes("brake")


def _write(tmp_path, text: str):
    path = tmp_path / "lead.csv"
    path.write_text(text)
    return path


def test_user_csv_is_interpolated_onto_dt(tmp_path) -> None:
    t = np.arange(0, 10.01, 0.2)
    v = 15 + np.sin(t)
    path = tmp_path / "lead.csv"
    pd.DataFrame({"t": t + 3.0, "v_l": v}).to_csv(path, index=False)
    cfg, x0, lead = _episodes(str(path), None)
    assert lead.steps == 200
    assert lead.v_l[2, 0].item() == pytest.approx(0.5 * (v[0] + v[1]))  # t = 0.1 s, mid-sample
    assert lead.v_l[4, 0].item() == pytest.approx(v[1])
    torch.testing.assert_close(lead.a_l[:, 0], (lead.v_l[1:, 0] - lead.v_l[:-1, 0]) / 0.05)
    traj = _rollout(_lqr(cfg), cfg, x0, lead)
    torch.testing.assert_close(traj.v_l[:, 0], lead.v_l[:-1, 0])


def test_user_csv_profiles(tmp_path) -> None:
    path = _write(
        tmp_path,
        "profile_id,t,v_l,a_l\na,0,10,0.5\na,1,10.5,0.5\na,2,11,0.5\nb,0,5,0\nb,1,5,0\n",
    )
    assert [r.profile_id for r in load_recordings(path)] == ["a", "b"]
    _, _, lead = _episodes(str(path), None, 'scenario.profile="a"')
    assert lead.names == ("a",) and lead.steps == 40
    assert bool((lead.a_l == 0.5).all())
    with pytest.raises(InputError, match=r"lead.csv: no profile_id 'c' \(profiles: a, b\)"):
        _episodes(str(path), None, 'scenario.profile="c"')


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("time,v_l\n0,1\n1,2\n", r"lead.csv: missing column 't' \(columns found: time, v_l\)"),
        ("t,speed\n0,1\n1,2\n", r"lead.csv: missing column 'v_l'"),
        ("t,v_l\n0,1\n0.5,2\n0.5,3\n", r"lead.csv: row 3 \(line 4\), column 't': t must increase"),
        ("t,v_l\n0,1\n1,nan\n", r"lead.csv: row 2 \(line 3\), column 'v_l': not a finite number"),
        ("t,v_l\n0,1\n1,\n", r"lead.csv: row 2 \(line 3\), column 'v_l': not a finite number"),
        ("t,v_l\n0,1\nx,2\n", r"lead.csv: row 2 \(line 3\), column 't': not a finite number"),
        ("t,v_l,a_l\n0,1,0\n1,2,NaN\n", r"row 2 \(line 3\), column 'a_l': not a finite number"),
        ("t,v_l\n0,1\n1,-0.5\n", r"lead.csv: row 2 \(line 3\), column 'v_l': negative speed -0.5"),
        ("t,v_l\n0,1\n", r"lead.csv: profile 'lead' has 1 row\(s\), needs at least 2"),
    ],
)
def test_bad_csv_is_refused_naming_file_row_and_column(tmp_path, text: str, message: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(InputError, match=message):
        _episodes(str(path), None)


def test_missing_csv(tmp_path) -> None:
    with pytest.raises(InputError, match="no such lead-profile CSV"):
        _episodes(str(tmp_path / "none.csv"), None)


def test_initial_state_sampling_is_seeded_and_in_range() -> None:
    cfg = apply_overrides(
        Config(), ["plant.init.ranges.z0=[-2, 2]", "plant.init.ranges.v_e0=[15, 25]"]
    )
    x0, _ = _draw(cfg, 500)
    assert x0[:, 0].min().item() >= -2 and x0[:, 0].max().item() <= 2
    assert x0[:, 2].min().item() >= 15 and x0[:, 2].max().item() <= 25
    assert bool((x0[:, 1] == 0).all())
    torch.testing.assert_close(_draw(cfg, 500)[0], x0)
    assert math.isclose(x0[:, 2].mean().item(), 20, abs_tol=0.5)
