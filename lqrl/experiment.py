"""The one place a validated `Config` becomes objects: the model, the LQR reference, the
Lyapunov candidate, the shield, the plant, the classical controllers, the learned policy and the
episode sets of evaluation and training.

Data flows one way (DESIGN): config -> `Experiment` -> rollout -> metrics, plots, training. Below
this module nothing reads a config; functions take the objects built here. Construction is lazy
where it can fail or cost (the LQR's Riccati solution, the certified candidate), so a command
that needs neither never pays for it, and the scenario is resolved at once, so a bad CSV or
profile is refused before anything runs.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from lqrl.config import (
    Config,
    InitialCondition,
    InitRanges,
    LyapunovConfig,
    resolved_bounds,
    update_config,
)
from lqrl.config.schema import check_initial_gap
from lqrl.control import (
    LQR,
    LinearController,
    LQRController,
    PIDController,
    VehicleLQR,
    VehicleLQRController,
    ZeroController,
)
from lqrl.control.base import MemorylessController
from lqrl.envs import (
    Controller,
    Episodes,
    ErrorDynamics,
    InitialStates,
    Mixture,
    Plant,
    Reward,
    Scenario,
)
from lqrl.envs.gym_env import ACCEnv
from lqrl.envs.vector_env import ACCVectorEnv
from lqrl.envs.vehicle import Actuator, EgoModel, Ranges, Sensors
from lqrl.errors import InputError
from lqrl.lyapunov import (
    AugmentedCandidate,
    Candidate,
    CertifiedCandidate,
    Judges,
    PaperCandidate,
)
from lqrl.policies import LearnedPolicy, MLPPolicy, QuantumPolicy
from lqrl.quantum import DiffMethod, NoiseModel
from lqrl.quantum.shots import Shots
from lqrl.shield import Barrier, Shield
from lqrl.verify import (
    CONDITIONS,
    DEFAULT_BOX,
    AugmentedCondition,
    Box,
    Certificate,
    ClosedLoop,
    Condition,
    certify,
)
from lqrl.verify.region import DEFAULT_DEPTH, MAX_CELLS

__all__ = ["CLASSICAL", "Experiment", "make_env", "make_vector_env"]

CLASSICAL = ("zero", "pid", "cth", "lqr")
"""The classical controllers by name, in table order."""


def _initial_states(init: InitialCondition, ranges: InitRanges | None) -> InitialStates:
    drawn = None if ranges is None else (ranges.z0, ranges.v_r0, ranges.v_e0)
    return InitialStates(fixed=(init.z0, init.v_r0, init.v_e0), ranges=drawn)


class Experiment:
    """Every object `config` describes, each built once (see the module docstring)."""

    def __init__(self, config: Config) -> None:
        self.config = config
        plant = config.plant
        self.dynamics = ErrorDynamics(h=plant.h, d0=plant.d0)
        self.reward = Reward(**config.reward.model_dump())
        self.actuator = Actuator(**plant.actuator.model_dump())
        """The ego's nominal actuator (`plant.actuator`)."""
        sensors = plant.sensors
        self.sensors = Sensors(
            (sensors.gap, sensors.v_r, sensors.v_e), tuple(sensors.bias), sensors.clip
        )
        """The ego's sensors (`plant.sensors`)."""
        self.scenario = Scenario.from_config(config.scenario)
        self.evaluation = Episodes(
            self.scenario,
            _initial_states(plant.init, plant.init.ranges),
            plant.duration,
            plant.dt,
            ego=EgoModel(self.actuator, self.sensors),
        )
        """The evaluation episodes: `plant.init` (sampled where it has ranges), `plant.duration`,
        the nominal vehicle with the configured sensors."""

    @cached_property
    def training_ego(self) -> EgoModel:
        """What a training episode draws of the ego: the sensors' errors and, with
        `train.mismatch`, its actuator's parameters (domain randomisation)."""
        ranges = self.config.train.mismatch
        drawn = None if ranges is None else Ranges(**ranges.model_dump())
        return EgoModel(self.actuator, self.sensors, drawn)

    @cached_property
    def training(self) -> Episodes | Mixture:
        """The training episodes: `train.init` and `train.duration` where given, else the
        plant's; with `train.mixture`, a mixture of its scenarios, recorded ones cut into
        windows (checked when first asked for, so a command that does not train never is)."""
        plant, train = self.config.plant, self.config.train
        init = _initial_states(plant.init, train.init or plant.init.ranges)
        duration = train.duration or plant.duration
        try:
            if train.init is not None:
                check_initial_gap("train.init", train.init.z0[0], train.init.v_e0[0], plant)
        except ValueError as err:
            raise InputError(str(err)) from None
        try:
            ego = self.training_ego
            if train.mixture is None:
                return Episodes(self.scenario, init, duration, plant.dt, ego=ego)
            parts = []
            for name in train.mixture:
                changes = {"scenario": {"name": name, "profile": None}}
                section = update_config(self.config, changes, "train.mixture").scenario
                parts.append(
                    Episodes(Scenario.from_config(section), init, duration, plant.dt, True, ego)
                )
            return Mixture(tuple(parts), tuple(train.mixture.values()))
        except InputError as err:
            raise InputError(f"training episodes (train.mixture, train.duration): {err}") from None

    @cached_property
    def lqr(self) -> LQR:
        """The LQR reference for the plant and the reward's weights."""
        return LQR.design(
            self.dynamics, self.config.plant.dt, self.config.reward.w_z, self.config.reward.w_a
        )

    @cached_property
    def vehicle_lqr(self) -> VehicleLQR:
        """The LQR on the nominal actuator's augmented model (lag and delay as states)."""
        cfg = self.config
        return VehicleLQR.design(
            self.dynamics, cfg.plant.dt, cfg.reward.w_z, cfg.reward.w_a, self.actuator
        )

    def _candidate(self, section: LyapunovConfig, kind: str | None = None) -> Candidate:
        """The candidate of a Lyapunov section on this plant: the kind it names, or `kind`
        ("paper" or "certified") with its constants."""
        if (kind or section.candidate) == "certified":
            return CertifiedCandidate.for_lqr(self.dynamics, self.lqr, section.c, section.lam)
        return PaperCandidate(self.dynamics, section.beta, section.gamma, section.c, section.lam)

    @cached_property
    def candidate(self) -> Candidate:
        """The configured Lyapunov candidate (`lyapunov.candidate`)."""
        return self._candidate(self.config.lyapunov)

    @cached_property
    def judges(self) -> Judges:
        """The configured candidate beside both kinds with the configured constants."""
        return Judges(self.candidate, lambda kind: self._candidate(self.config.lyapunov, kind))

    @cached_property
    def _unshielded(self) -> Plant:
        plant = self.config.plant
        return Plant(
            dynamics=self.dynamics,
            dt=plant.dt,
            u_min=plant.u_min,
            u_max=plant.u_max,
            reward=self.reward,
            candidate=self.candidate,
            actuator=self.actuator,
        )

    @cached_property
    def shield(self) -> Shield:
        """The shield for the plant, on its candidate (whether it is on is `plant`'s business)."""
        section = self.config.lyapunov.shield
        return Shield.build(
            self._unshielded,
            d_min=section.d_min,
            lead_decel=section.lead_decel,
            ego_decel=section.ego_decel,
            decrease=section.decrease,
            bounds=resolved_bounds(self.config.plant, section),
        )

    @cached_property
    def training_barrier(self) -> Barrier:
        """The barrier of training's collision-barrier term (`train.barrier`): both cars at the
        comfort braking -plant.u_min, so it falls below 0 once the ego could no longer stop
        behind a lead braking as hard as the ego comfortably can."""
        plant, comfort = self.config.plant, -self.config.plant.u_min
        return Barrier(self.dynamics, plant.dt, self.config.lyapunov.shield.d_min, comfort, comfort)

    def plant_with(self, shield: bool) -> Plant:
        """The plant, behind the shield or not (training differentiates the unshielded one)."""
        return replace(self._unshielded, shield=self.shield) if shield else self._unshielded

    @cached_property
    def plant(self) -> Plant:
        """The configured plant: behind the shield when `lyapunov.shield.enabled`."""
        return self.plant_with(self.config.lyapunov.shield.enabled)

    def controller(self, name: str) -> Controller:
        """A classical controller by name (`CLASSICAL`) with the configured gains."""
        gains = self.config.controllers
        if name == "zero":
            return ZeroController()
        if name == "pid":
            pid = gains.pid
            return PIDController(pid.kp, pid.ki, pid.kd, self.config.plant.dt, pid.tf)
        if name == "cth":
            return LinearController(gains.cth.k1, gains.cth.k2)
        if name == "lqr":
            if self.actuator.ideal:
                return LQRController(self.lqr)
            plant = self.config.plant
            return VehicleLQRController(self.vehicle_lqr, plant.u_min, plant.u_max)
        raise ValueError(f"unknown controller {name!r} (choose from {', '.join(CLASSICAL)})")

    def controllers(self) -> dict[str, Controller]:
        """Zero, PID, CTH and LQR with the configured gains, by name."""
        return {name: self.controller(name) for name in CLASSICAL}

    def policy(
        self,
        diff_method: str = DiffMethod.AUTOGRAD,
        dtype: torch.dtype = torch.float32,
        generator: torch.Generator | None = None,
    ) -> LearnedPolicy:
        """A fresh learned policy of `policy.kind` for the plant's limits, its initial weights
        drawn from `generator`; `diff_method` is the quantum circuit's."""
        pol, plant = self.config.policy, self.config.plant
        if pol.kind == "mlp":
            return MLPPolicy(
                plant.u_min,
                plant.u_max,
                pol.input_scale,
                hidden=pol.hidden,
                init_gain=pol.mlp_init_gain,
                dtype=dtype,
                generator=generator,
                overshoot=pol.head_overshoot,
            )
        return QuantumPolicy(
            plant.u_min,
            plant.u_max,
            pol.input_scale,
            n_layers=pol.n_layers,
            entangler=pol.entangler,
            encoding_scale=pol.encoding_scale,
            init=pol.init,
            init_spread=pol.init_spread,
            s0=pol.s0,
            b0=pol.b0,
            diff_method=diff_method,
            dtype=dtype,
            generator=generator,
            noise=self.noise,
            overshoot=pol.head_overshoot,
        )

    @cached_property
    def noise(self) -> NoiseModel | None:
        """The noise the policy circuit runs under (`execution.noise`; None: exact)."""
        section = self.config.execution.noise
        if section is None:
            return None
        model = NoiseModel(**section.model_dump())
        return None if model.noiseless else model

    @property
    def execution_text(self) -> str | None:
        """How the policy circuit is executed, e.g. 'noise depolarizing=0.01, 1000 shots'
        (None: exactly)."""
        shots = self.config.execution.shots
        parts = [] if self.noise is None else [f"noise {self.noise.text()}"]
        parts += [] if shots is None else [f"{shots} shots"]
        parts += ["on Qiskit Aer"] if self.config.execution.backend == "aer" else []
        return ", ".join(parts) or None

    def shot_generator(self) -> torch.Generator:
        """A fresh generator of the shots, seeded by `execution.seed`."""
        return torch.Generator().manual_seed(self.config.execution.seed)

    def executed(self, controller: Controller) -> Controller:
        """`controller` as this config executes it: a quantum policy under `execution.noise`
        and `execution.shots` (a copy, its shots drawn from `shot_generator`; exact when there
        are neither); any other controller as it is."""
        if not isinstance(controller, QuantumPolicy):
            return controller
        own = copy.deepcopy(controller)
        own.vqc.noise = self.noise
        execution = self.config.execution
        own.vqc.shots = own.vqc.aer = None
        if execution.shots is not None and execution.backend == "aer":
            from lqrl.quantum.aer import AerBackend

            own.vqc.aer = AerBackend(
                own.vqc.spec, execution.shots, self.noise, self.shot_generator()
            )
        elif execution.shots is not None:
            own.vqc.shots = Shots(execution.shots, self.shot_generator())
        return own

    def closed_loop(self, controller: Controller, shield: bool = False) -> ClosedLoop:
        """`controller` as the plant applies it, exactly and over boxes (`lqrl.verify`): u
        clipped to [u_min, u_max] and, with `shield`, behind the barrier shield. A controller
        with memory is an `InputError`."""
        if not isinstance(controller, MemorylessController):
            raise InputError(
                f"verify: {type(controller).__name__} has memory; the certificate is for a "
                "memoryless closed loop u = pi(x)"
            )
        if shield and self.shield.robust:
            raise InputError(
                "verify --shield: the robust shield keeps a memory of the commands it gave, so "
                "its closed loop is not a function of the state alone; verify without --shield "
                "(or on the ideal plant's shield, lyapunov.shield.bounds=null)"
            )
        plant = self.config.plant
        return ClosedLoop.build(
            controller, plant.u_min, plant.u_max, self.shield if shield else None
        )

    @cached_property
    def augmented_candidate(self) -> AugmentedCandidate:
        """The certified candidate on the actuator's augmented state (lag and delay as states,
        `lqrl.lyapunov.AugmentedCandidate`) for the nominal actuator, the reward's weights and
        `lyapunov.c`."""
        cfg = self.config
        return AugmentedCandidate.for_actuator(
            self.dynamics,
            cfg.plant.dt,
            self.actuator,
            cfg.reward.w_z,
            cfg.reward.w_a,
            cfg.lyapunov.c,
            (cfg.plant.u_min, cfg.plant.u_max),
        )

    @cached_property
    def certified_reference(self) -> MemorylessController:
        """The linear law the certificate's candidate is built for, the row a certificate is
        judged against: the LQR on the ideal plant; on a plant with an actuator model, the
        static law on (z, v_r) of `augmented_candidate` (the augmented LQR feeds back the
        actuator's state, which a memoryless policy does not see)."""
        if self.actuator.ideal:
            controller = self.controller("lqr")
            assert isinstance(controller, MemorylessController)
            return controller
        k = self.augmented_candidate.gain
        return LinearController(float(k[0]), float(k[1]))

    def condition(
        self, a_max: float = 0.0, kind: Literal["continuous", "discrete"] = "continuous"
    ) -> Condition:
        """The certified candidate's decrease condition on (z, v_r) for |a_l| <= a_max [m/s^2]:
        "continuous" (the penalty's) or "discrete" (the Euler plant's one-step decrease). On
        the ideal plant it is the certificate's; on one with an actuator model it is the
        training's region term, and the certificate's is `certificate_condition`."""
        candidate = self.judges.certified
        assert isinstance(candidate, CertifiedCandidate)
        return Condition.of(candidate, a_max, kind, self.config.plant.dt)

    def certificate_condition(
        self, a_max: float = 0.0, kind: Literal["continuous", "discrete"] = "continuous"
    ) -> Condition | AugmentedCondition:
        """The condition `certify` proves for |a_l| <= a_max [m/s^2]: `condition` on the ideal
        plant; on a plant with an actuator model, the augmented candidate's on the augmented
        state (`lqrl.verify.augmented`)."""
        if self.actuator.ideal:
            return self.condition(a_max, kind)
        return AugmentedCondition.of(self.augmented_candidate, a_max, kind)

    def lead_acceleration_bound(self) -> float:
        """The largest |a_l| [m/s^2] the evaluation episodes' leads reach, rounded up to
        0.1 m/s^2: the effective a_l (a lead that would reverse stops), a recording's from its
        speeds; a cut-in's change of lead is not an acceleration. 1.3 for `paper` (1.263)."""
        dt = self.config.plant.dt
        x0, lead = self.evaluation.draw(dtype=torch.float64)
        if lead.v_l is not None:
            a_l = (lead.v_l[1:] - lead.v_l[:-1]) / dt
        else:
            v_l, steps = self.dynamics.lead_speed(x0), []
            for asked in lead.a_l.to(torch.float64).unbind(0):
                effective, v_l = self.dynamics.next_lead(v_l, asked, dt)
                steps.append(effective)
            a_l = torch.stack(steps)
        valid = lead.valid.to(torch.bool)
        reach = float(a_l[valid].abs().max()) if bool(valid.any()) else 0.0
        return math.ceil(reach * 10.0 - 1e-9) / 10.0

    def certify(
        self,
        controller: Controller,
        *,
        shield: bool = False,
        a_max: float = 0.0,
        box: Box = DEFAULT_BOX,
        core: float | None = None,
        depth: int = DEFAULT_DEPTH,
        max_cells: int = MAX_CELLS,
        kinds: Sequence[Literal["continuous", "discrete"]] = CONDITIONS,
    ) -> dict[str, Certificate]:
        """The largest verified sublevel sets of the certified candidate (with this config's
        constants) under `controller`'s closed loop (`closed_loop`), for |a_l| <= a_max
        [m/s^2] and every v_e in `box`: one for the continuous-time condition the penalty
        uses ("continuous"), one for the plant's one-step decrease ("discrete"), or those of
        `kinds`. `lqrl.verify` for the method. On a plant with an actuator lag or delay, the
        candidate and the conditions are on the augmented state (`condition`), for the
        nominal actuator and exact sensors, without a shield (refused)."""
        if shield and not self.actuator.ideal:
            raise InputError(
                "verify --shield: on a plant with an actuator model the certificate is of the "
                "unshielded loop (the shield for it is the robust one, which keeps a memory of "
                "its commands); verify without --shield"
            )
        if isinstance(controller, VehicleLQRController) and not self.actuator.ideal:
            return self._certify_vehicle_lqr(controller, a_max, box, core, depth, max_cells, kinds)
        loop = self.closed_loop(controller, shield)
        return {
            kind: certify(
                loop, self.certificate_condition(a_max, kind), box, core, depth, max_cells
            )
            for kind in kinds
        }

    def _certify_vehicle_lqr(
        self,
        controller: VehicleLQRController,
        a_max: float,
        box: Box,
        core: float | None,
        depth: int,
        max_cells: int,
        kinds: Sequence[Literal["continuous", "discrete"]],
    ) -> dict[str, Certificate]:
        """`certify` for the augmented model's LQR, u = K xi: its memory is the actuator's
        state on the nominal plant, so K xi folds into the condition (`AugmentedCondition.of`
        with `feedback`) and the residual law is u' = 0, up to the level where |K xi| reaches
        the nearer of u_min, u_max (rho_sat = u_lim^2 / K P^-1 K^T; above it the clipped law
        is not linear in the actuator's state, which the cells span)."""
        plant = self.config.plant
        gain = controller.lqr.gain[0]
        p = self.augmented_candidate.p
        reach = min(-plant.u_min, plant.u_max)
        ceiling = reach**2 / float(gain @ np.linalg.solve(p, gain))
        loop = self.closed_loop(ZeroController(), False)
        return {
            kind: certify(
                loop,
                AugmentedCondition.of(self.augmented_candidate, a_max, kind, feedback=gain),
                box,
                core,
                depth,
                max_cells,
                ceiling=ceiling,
            )
            for kind in kinds
        }

    def verified_a_l_max(
        self, controller: Controller, top: float = 3.0, steps: int = 4
    ) -> float | None:
        """The largest |a_l| bound A [m/s^2] (to `top` / 2^steps) for which `controller` has a
        verified set under both conditions (`certify`; on a plant with an actuator model, the
        augmented certificate), by bisection over [0, top]; None where it has none even at 0
        or for a controller with memory (but the augmented model's LQR, whose memory is the
        actuator's state)."""
        vehicle = isinstance(controller, VehicleLQRController) and not self.actuator.ideal
        if not vehicle and not isinstance(controller, MemorylessController):
            return None

        def holds(a_max: float) -> bool:
            try:
                certificates = self.certify(controller, a_max=a_max)
            except InputError:
                # The excluded core grows with a_max^2 and no longer fits the box.
                return False
            return all(c.rho > c.core for c in certificates.values())

        if not holds(0.0):
            return None
        lo, hi = 0.0, top
        if holds(hi):
            return hi
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if holds(mid) else (lo, mid)
        return lo

    def env(self, render_mode: str | None = None, training: bool = False) -> ACCEnv:
        """`lqrl/ACC-v0` on the configured plant and the evaluation episodes (with
        `training`: the training episodes, `Experiment.training`)."""
        return ACCEnv(self.plant, self.training if training else self.evaluation, render_mode)

    def vector_env(self, num_envs: int, training: bool = False) -> ACCVectorEnv:
        """`num_envs` episodes of `env` stepped as one batch (`lqrl.envs.ACCVectorEnv`)."""
        return ACCVectorEnv(self.plant, self.training if training else self.evaluation, num_envs)


def env_config(
    config: Config | Mapping[str, Any] | str | Path | None = None,
    scenario: str | None = None,
    shield: bool | None = None,
) -> Config:
    """The config of `make_env`'s kwargs: a `Config`, a dict of one (validated), a JSON file
    or None (the embedded default), then the scenario's name and the shield's switch where
    given; anything invalid is an `InputError` of one line."""
    from lqrl.config import config_from_dict, load_config, update_config

    if config is None:
        cfg = Config()
    elif isinstance(config, Config):
        cfg = config
    elif isinstance(config, Mapping):
        cfg = config_from_dict(dict(config))
    else:
        cfg = load_config(config)
    changes: dict[str, Any] = {}
    if scenario is not None:
        changes["scenario"] = {"name": scenario, "profile": None}
    if shield is not None:
        changes["lyapunov"] = {"shield": {"enabled": bool(shield)}}
    return update_config(cfg, changes, source="gymnasium.make") if changes else cfg


def make_env(
    config: Config | Mapping[str, Any] | str | Path | None = None,
    render_mode: str | None = None,
    *,
    scenario: str | None = None,
    training: bool = False,
    shield: bool | None = None,
) -> ACCEnv:
    """The entry point of `gymnasium.make("lqrl/ACC-v0", ...)`: the env of `config` (a
    `Config`, a dict, a JSON file; default the embedded default) on `scenario` (a name,
    ngsim[:ID] or a CSV path; default the config's), its evaluation episodes or, with
    `training`, the training distribution (`Experiment.training`: the mixture of scenarios,
    initial states and vehicles drawn per episode), behind the safety shield if `shield`."""
    return Experiment(env_config(config, scenario, shield)).env(render_mode, training=training)


def make_vector_env(
    num_envs: int = 1,
    config: Config | Mapping[str, Any] | str | Path | None = None,
    *,
    scenario: str | None = None,
    training: bool = False,
    shield: bool | None = None,
) -> ACCVectorEnv:
    """The entry point of `gymnasium.make_vec("lqrl/ACC-v0", num_envs=K,
    vectorization_mode="vector_entry_point", ...)`: the native vector env, kwargs as
    `make_env`."""
    cfg = env_config(config, scenario, shield)
    return Experiment(cfg).vector_env(num_envs, training=training)
