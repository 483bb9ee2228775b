"""The robust barrier shield (`lqrl.shield.RobustBarrier`): the one-step barrier where the bounds
are ideal, its worst case recursive along the emergency command for every plant inside the
bounds, and no collision at the corners of the bounds for any controller."""

import itertools
from dataclasses import replace

import pytest
import torch

from lqrl.config import Config, apply_overrides
from lqrl.control import MemorylessController
from lqrl.envs import rollout
from lqrl.envs.vehicle import EgoDraw
from lqrl.experiment import Experiment
from lqrl.results import measure
from lqrl.shield import Barrier, RobustBarrier, stopping_sum
from tests.helpers import IDEAL

pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64
BOUNDS = (
    'lyapunov.shield.bounds={"tau": 0.5, "delay": 0.2, "brake_gain": 0.8, "gap": 1.5, '
    '"v_r": 0.9, "v_e": 0.3}'
)
ROBUST = [
    "plant.actuator.tau=0.3",
    "plant.actuator.delay=0.1",
    BOUNDS,
    "lyapunov.shield.ego_decel=10",
]


class _Uniform(MemorylessController):
    def __init__(self, seed: int) -> None:
        super().__init__()
        self.gen = torch.Generator().manual_seed(seed)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (torch.rand(x.shape[0], generator=self.gen, dtype=F64) * 6 - 3).to(x)


def test_the_euler_stopping_sum_is_exact() -> None:
    v = torch.tensor([0.0, 0.3, 1.0, 7.77, 30.0], dtype=F64)
    for decel in (3.0, 8.0):
        by_steps = []
        for speed in v.tolist():
            total, s = 0.0, speed
            while s > 0:
                total += 0.05 * s
                s -= 0.05 * decel
            by_steps.append(total)
        torch.testing.assert_close(stopping_sum(v, decel, 0.05), torch.tensor(by_steps, dtype=F64))


def test_ideal_bounds_keep_the_one_step_barrier() -> None:
    experiment = Experiment(apply_overrides(IDEAL, ["lyapunov.shield.enabled=true"]))
    assert (
        type(experiment.shield.barrier) is Barrier
        and experiment.plant.initial(torch.tensor([[0.0, 0.0, 20.0]], dtype=F64)).rows is None
    )
    robust = Experiment(apply_overrides(Config(), [*ROBUST, "lyapunov.shield.enabled=true"]))
    assert isinstance(robust.shield.barrier, RobustBarrier) and robust.shield.queue == 4


def _corners(batch: int, steps: int, gen: torch.Generator) -> EgoDraw:
    """`batch` episodes (corner-major) at each corner of the bounds: tau 0 or 0.5 s, delay 0 or
    0.2 s, brake gain 0.8 or 1.2, drive gain 1, sensor errors none or gap sigma 0.5 m and v_r
    0.3 m/s, v_e 0.1 m/s truncated at 3 sigma (the bounds' 1.5 m, 0.9 m/s, 0.3 m/s)."""
    parts = []
    for tau, delay, brake, noisy in itertools.product((0.0, 0.5), (0.0, 0.2), (0.8, 1.2), (0, 1)):
        normal = torch.randn(steps, batch, 3, generator=gen, dtype=F64).clamp(-3.0, 3.0)
        sigma = torch.tensor([0.5, 0.3, 0.1], dtype=F64) * noisy
        full = torch.full((batch,), 1.0, dtype=F64)
        parts.append(EgoDraw(full * tau, full * delay, full, full * brake, normal * sigma))
    return EgoDraw(
        *(
            torch.cat([getattr(p, n) for p in parts])
            for n in ("tau", "delay", "drive_gain", "brake_gain")
        ),
        noise=torch.cat([p.noise for p in parts], dim=1),
    )


def test_no_plant_within_the_bounds_collides() -> None:
    """Every corner of the bounds (16 plants) on hard braking, emergency stops and cut-ins side
    by side, the LQR on the augmented model, the CTH law and a uniformly random controller: no
    collision, the gap never below d_min; unshielded, the same episodes collide."""
    leads, starts = [], []
    gen = torch.Generator().manual_seed(0)
    for scenario in ("emergency", "hard-brake", "cut-in"):
        cfg = apply_overrides(
            Config(),
            [
                *ROBUST,
                f"scenario.name={scenario}",
                "plant.duration=16",
                "scenario.cut_in.t_cut=[2,6]",
            ],
        )
        x0, lead = Experiment(cfg).evaluation.draw(3, gen, F64)
        leads.append(lead)
        starts.append(x0)
    x0, lead = torch.cat(starts).repeat(16, 1), type(leads[0]).concat(leads)
    lead = lead.select(torch.arange(16 * lead.batch) % lead.batch)
    lead = type(lead)(**{**lead.__dict__, "ego": _corners(9, lead.steps, gen)})
    experiment = Experiment(cfg)
    controllers = {
        "lqr": experiment.controller("lqr"),
        "cth": experiment.controller("cth"),
        "uniform": _Uniform(1),
    }
    collided_without = 0
    for name, controller in controllers.items():
        with torch.no_grad():
            shielded = rollout(controller, experiment.plant_with(True), x0, lead)
            plain = rollout(controller, experiment.plant_with(False), x0, lead)
        figures = measure(shielded, ["collisions", "min_gap"])
        assert figures["collisions"] == 0, name
        assert figures["min_gap"] >= cfg.lyapunov.shield.d_min - 1e-9, name
        collided_without += measure(plain, ["collisions"])["collisions"]
    assert collided_without > 20


def test_the_worst_case_is_recursive_along_the_emergency_command() -> None:
    """From states the robust barrier passes, commanding -ego_decel on plants drawn inside the
    bounds (exact sensors, so the check sees the truth): the margin of the true state stays
    >= 0 at every later step, as the recursion argument says, and the true gap >= d_min."""
    cfg = apply_overrides(
        Config(), [*ROBUST, "lyapunov.shield.enabled=true", "scenario.name=emergency"]
    )
    experiment = Experiment(cfg)
    barrier = experiment.shield.barrier
    assert isinstance(barrier, RobustBarrier)
    # The emergency command unclipped: a plant whose comfort floor is the shield's braking.
    plant = replace(experiment.plant_with(False), u_min=-barrier.ego_decel)
    gen = torch.Generator().manual_seed(4)
    n = 4000
    v_e = 5 + 30 * torch.rand(n, generator=gen, dtype=F64)
    v_r = -6 + 8 * torch.rand(n, generator=gen, dtype=F64)
    z = -10 + 20 * torch.rand(n, generator=gen, dtype=F64)
    x0 = torch.stack((z, v_r, v_e), -1)
    # Exact sensors: the barrier's error bounds are dropped for this check of the truth.
    exact = RobustBarrier(**{**barrier.__dict__, "errors": (0.0, 0.0, 0.0)})
    draw = EgoDraw(
        0.5 * torch.rand(n, generator=gen, dtype=F64),
        0.2 * torch.rand(n, generator=gen, dtype=F64),
        1.0 + 0.2 * torch.rand(n, generator=gen, dtype=F64),
        0.8 + 0.4 * torch.rand(n, generator=gen, dtype=F64),
    )
    state = plant.initial(x0, draw, queue=barrier.queue)
    state = type(state)(**{**state.__dict__, "bound": torch.zeros(n, dtype=F64)})
    brake = torch.full((n,), -barrier.ego_decel, dtype=F64)
    safe = exact.margin(exact.situation(plant.observe(state), state.queue), brake, state.bound) >= 0
    assert 0.2 < float(safe.double().mean()) < 0.95
    lead_a = -9.0 * torch.rand(n, generator=gen, dtype=F64)
    for _ in range(200):
        x = plant.observe(state)
        margin = exact.margin(exact.situation(x, state.queue), brake, state.bound)
        assert bool((margin[safe] >= -1e-9).all())
        assert bool((state.d[safe] >= cfg.lyapunov.shield.d_min - 1e-9).all())
        bound = exact.next_bound(brake, state.queue, state.bound)
        _, state = plant.step(state, brake, lead_a)
        state = type(state)(**{**state.__dict__, "bound": bound})
