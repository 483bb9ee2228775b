"""The ego vehicle (`lqrl.envs.vehicle`): the lag's exact discretisation, whole and fractional
delays, gains and reach, the sensors' errors, and the ideal vehicle being the paper's plant."""

import math

import pytest
import torch

from lqrl.config import Config, apply_overrides
from lqrl.control import LQRController, MemorylessController
from lqrl.envs import rollout
from lqrl.envs.vehicle import EgoDraw, EgoModel, Ranges, Sensors, delay_weights, lag_coefficients
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from tests.helpers import IDEAL

F64 = torch.float64


class _Schedule(MemorylessController):
    """u_k from a fixed schedule [T] (the same for every episode), whatever the state."""

    def __init__(self, schedule: torch.Tensor) -> None:
        super().__init__()
        self.schedule = schedule
        self.k = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u = self.schedule[self.k].expand(x.shape[0]).to(x)
        self.k += 1
        return u


def _experiment(*overrides: str, duration: float = 3.0) -> Experiment:
    """The ideal plant with the vehicle's parameters `overrides` changed."""
    base = ["lyapunov.candidate=paper", f"plant.duration={duration}", "plant.init.v_e0=10"]
    return Experiment(apply_overrides(IDEAL, [*base, *overrides]))


def _run(experiment: Experiment, schedule: torch.Tensor):
    x0, lead = experiment.evaluation.draw(dtype=F64)
    with torch.no_grad():
        return rollout(_Schedule(schedule), experiment.plant, x0, lead)


def test_the_lag_is_discretised_exactly() -> None:
    """A constant command from rest through a lag tau: a(t) = u (1 - exp(-t / tau)) and
    v_e(t) = v0 + u (t - tau (1 - exp(-t / tau))), at every step to round-off (not Euler's
    O(dt)), for a lag longer than dt and one far below it."""
    for tau in (0.3, 1e-4):
        experiment = _experiment(f"plant.actuator.tau={tau}")
        traj = _run(experiment, torch.full((60,), 1.5, dtype=F64))
        t = traj.t[:, 0]
        v_exact = 10.0 + 1.5 * (t - tau * -torch.expm1(-t / tau))
        torch.testing.assert_close(traj.v_e[:, 0], v_exact, rtol=1e-13, atol=1e-12)
        # a_e is the step's mean acceleration: (v(t + dt) - v(t)) / dt.
        dt = experiment.config.plant.dt
        torch.testing.assert_close(traj.a_e[:-1, 0], (v_exact[1:] - v_exact[:-1]) / dt)
    alpha, beta = lag_coefficients(torch.tensor([0.0, 0.3], dtype=F64), 0.05)
    assert alpha.tolist() == [0.0, pytest.approx(math.exp(-0.05 / 0.3), rel=1e-15)]
    assert beta[0] == 0.0 and beta[1] == pytest.approx(0.3 * (1 - math.exp(-1 / 6)) / 0.05)


def test_the_vehicle_path_at_ideal_values_is_the_paper_plant_to_the_bit() -> None:
    """Episodes that draw an ideal vehicle (zero lag and delay, unit gains, no noise) run
    through the vehicle's recursion and give the ideal plant's numbers exactly."""
    experiment = _experiment("scenario.name=random", "plant.init.ranges.z0=[-3,3]")
    x0, lead = experiment.evaluation.draw(8, dtype=F64)
    ideal = rollout(LQRController(experiment.lqr), experiment.plant, x0, lead)
    drawn = type(lead)(**{**lead.__dict__, "ego": EgoModel().nominal(8)})
    through = rollout(LQRController(experiment.lqr), experiment.plant, x0, drawn)
    for name in ("z", "v_r", "v_e", "d", "u", "a_e", "V", "V_dot", "reward"):
        assert torch.equal(getattr(ideal, name), getattr(through, name)), name


@pytest.mark.parametrize("delay", [0.1, 0.125])
def test_a_delayed_command_arrives_whole_steps_later_or_blended(delay: float) -> None:
    """A command step at k = 10 moves the ego's acceleration at 10 + n for delay n dt, and by
    (1 - f, f) over steps 10 + n and 11 + n for (n + f) dt."""
    experiment = _experiment(f"plant.actuator.delay={delay}")
    schedule = torch.zeros(60, dtype=F64)
    schedule[10:] = 2.0
    a_e = _run(experiment, schedule).a_e[:, 0]
    n, f = divmod(round(delay / 0.05 * 1000), 1000)
    assert torch.all(a_e[: 10 + n] == 0.0)
    if f == 0:
        assert torch.all(a_e[10 + n :] == 2.0)
    else:
        assert a_e[10 + n] == pytest.approx(2.0 * (1 - f / 1000))
        assert torch.all(a_e[11 + n :] == 2.0)
    weights = delay_weights(torch.tensor([0.0, 0.1, 0.125], dtype=F64), 0.05, 3)
    expected = [[1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 0.5]]
    torch.testing.assert_close(weights, torch.tensor(expected, dtype=F64))


def test_gains_scale_and_the_reach_clips_the_achieved_acceleration() -> None:
    experiment = _experiment(
        "plant.actuator.brake_gain=0.8", "plant.actuator.drive_gain=1.1",
        "plant.actuator.a_max=3.2", "plant.actuator.a_min=-10",
    )  # fmt: skip
    schedule = torch.tensor([-2.0, 1.0, 3.0, -3.0], dtype=F64).repeat(15)
    a_e = _run(experiment, schedule).a_e[:4, 0]
    torch.testing.assert_close(a_e, torch.tensor([-1.6, 1.1, 3.2, -2.4], dtype=F64))


def test_sensor_errors_are_bounded_reproducible_and_only_what_the_controller_sees() -> None:
    """The errors stay within clip sigma + |bias|, the same seed draws the same ones, the
    trajectory logs the true state, and a controller acting on z sees the measured one."""
    sensors = Sensors((0.5, 0.3, 0.1), (0.2, 0.0, -0.05), clip=2.0)
    noise = sensors.draw(2000, 64, torch.Generator().manual_seed(3))
    bias = torch.tensor(sensors.bias, dtype=F64)
    largest = torch.tensor(sensors.largest, dtype=F64)
    assert torch.all((noise - bias).abs() <= 2.0 * torch.tensor(sensors.sigma, dtype=F64))
    assert torch.all(noise.abs() <= largest + 1e-12)
    assert torch.equal(noise, sensors.draw(2000, 64, torch.Generator().manual_seed(3)))
    # About 95% of a Gaussian lies within 2 sigma: the truncation hits the rest.
    at_edge = ((noise - bias).abs() == 2.0 * torch.tensor(sensors.sigma, dtype=F64)).double()
    assert 0.03 < float(at_edge.mean()) < 0.07

    experiment = _experiment("plant.sensors.gap=0.5", "plant.sensors.v_r=0.3")
    x0, lead = experiment.evaluation.draw(4, dtype=F64)
    assert lead.ego is not None and lead.ego.noise is not None
    again = experiment.evaluation.draw(4, dtype=F64)[1]
    assert again.ego is not None and torch.equal(lead.ego.noise, again.ego.noise)
    seen: list[torch.Tensor] = []

    class _Watch(MemorylessController):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            seen.append(x.clone())
            return torch.zeros_like(x[..., 0])

    traj = rollout(_Watch(), experiment.plant, x0, lead)
    # u = 0 from rest: the true state is the noiseless one, the measured one adds the errors.
    quiet = rollout(_Watch(), experiment.plant, x0, type(lead)(**{**lead.__dict__, "ego": None}))
    torch.testing.assert_close(traj.z, quiet.z, rtol=0, atol=0)
    e = lead.ego.noise
    measured = torch.stack(seen[: lead.steps])
    torch.testing.assert_close(measured[..., 0] - traj.z, e[..., 0] - 1.2 * e[..., 2])
    torch.testing.assert_close(measured[..., 1] - traj.v_r, e[..., 1])


def test_domain_randomisation_draws_each_episodes_vehicle() -> None:
    model = EgoModel(ranges=Ranges(tau=(0.1, 0.5), delay=(0.0, 0.2), brake_gain=(0.8, 1.0)))
    draw = model.draw(1000, 10, torch.Generator().manual_seed(0))
    assert isinstance(draw, EgoDraw) and draw.noise is None
    for name, (low, high) in (("tau", (0.1, 0.5)), ("delay", (0.0, 0.2)), ("brake_gain", (0.8, 1))):
        values = getattr(draw, name)
        assert low <= float(values.min()) < low + 0.01 and high - 0.01 < float(values.max()) <= high
    assert torch.all(draw.drive_gain == 1.0)
    assert model.queue(0.05) == 4
    cfg = apply_overrides(IDEAL, ["train.mismatch.tau=[0.1,0.5]", "train.mismatch.delay=[0,0.2]"])
    _, lead = Experiment(cfg).training.draw(16, torch.Generator().manual_seed(0), F64)
    assert lead.ego is not None and len(set(lead.ego.tau.tolist())) == 16
    assert Experiment(cfg).evaluation.draw(dtype=F64)[1].ego is None


@pytest.mark.parametrize(
    ("override", "allowed"),
    [
        ("plant.actuator.tau=-0.1", "greater than or equal to 0"),
        ("plant.actuator.delay=2.5", "less than or equal to 2"),
        ("plant.actuator.delay=1.0", "more than the 400"),
        ("plant.actuator.brake_gain=0", "greater than 0"),
        ("plant.sensors.gap=-1", "greater than or equal to 0"),
        ("plant.actuator.a_min=-2", "less than the comfort range"),
        ("lyapunov.shield.bounds.tau=0.1", "the shield would not hold"),
    ],
)
def test_bad_vehicles_are_refused_in_one_line(override: str, allowed: str) -> None:
    base = ["plant.dt=0.001", "plant.actuator.tau=0.3"] if "delay=1.0" in override else []
    if "bounds" in override:
        base = ["plant.actuator.tau=0.3"]
    with pytest.raises(InputError, match=allowed) as err:
        apply_overrides(Config(), [*base, override])
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    "override",
    [
        "plant.actuator.tau=-0.1",
        "plant.actuator.delay=NaN",
        "plant.sensors.v_r=-0.5",
        "plant.actuator.brake_gain=0",
        "plant.actuator.delay=21",
        'lyapunov.shield.bounds={"tau": 0.1}',
    ],
)
def test_bad_vehicles_on_the_command_line_write_nothing(override, tmp_path, capsys) -> None:
    """One line, exit code 2, no folder: the bounds tighter than the default car (tau 0.3 s)
    are refused, since the shield's guarantee would not hold for the car it runs on."""
    from lqrl.cli import main

    out = tmp_path / "sim"
    code = main(
        ["simulate", "--controller", "lqr", "--no-video", "--out", str(out), "--set", override]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and not out.exists()
