"""The configuration schema: one pydantic model per section; `Config()` is the embedded default.

The embedded default keeps the paper's Table III (appendix A: dt 0.05 s, h 1.2 s, d0 5 m, u in [-3,
3] m/s^2, beta 0.6, gamma 0.05, lambda 2.0, c 0.05, 30 s) where it works and changes what training
needs to reach LQR-level control: the certified Lyapunov candidate, and the optimiser, learning
rate, clipping, episodes, batch, sampled starts and horizon of the `train` section
(docs/reference/config.md lists each). configs/paper.json holds Table III exactly. Every numeric
field has a range and every section forbids unknown keys, so a typo or an out-of-range value is
refused naming the field and what is allowed. Loading from JSON, the one-line error text and the
`--set` language live beside this module (`lqrl.config.loading`, `lqrl.config.overrides`); turning a
config into objects is `lqrl.experiment`'s job.

A new section is a new `_Section` subclass and one more field on `Config`.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    model_validator,
)

from lqrl.limits import MAX_AER_SHOTS, MAX_SHOTS, check_steps

__all__ = [
    "ActuatorConfig",
    "CTHGains",
    "Config",
    "ControllersConfig",
    "CutInConfig",
    "EmergencyConfig",
    "ExecutionConfig",
    "GradMethod",
    "HardBrakeConfig",
    "InitRanges",
    "InitialCondition",
    "LyapunovConfig",
    "MismatchRanges",
    "NoiseConfig",
    "PIDGains",
    "PlantConfig",
    "PolicyConfig",
    "RandomLeadConfig",
    "RegionConfig",
    "RewardConfig",
    "ScenarioConfig",
    "SensorsConfig",
    "ShieldBounds",
    "ShieldConfig",
    "StopAndGoConfig",
    "StringTermConfig",
    "TrainConfig",
    "resolved_bounds",
    "sensor_errors",
]


class GradMethod(StrEnum):
    """How the trainer obtains dJ/dtheta (section III-F); `lqrl.train.gradients` has the detail.

    `autograd` and `param-shift` backpropagate through the rollout and differentiate the circuit
    by the quantum engine's method of the same name (`lqrl.quantum.DiffMethod`); `fd` is the
    paper's black-box finite differences of J over theta and never differentiates anything.
    """

    AUTOGRAD = "autograd"
    PARAM_SHIFT = "param-shift"
    FD = "fd"


class _Section(BaseModel):
    # Numbers and flags are strict (StrictFloat, StrictInt, StrictBool): "1", "0.1" or true
    # where a number belongs are refused rather than coerced.
    model_config = ConfigDict(extra="forbid", frozen=True)


def _bounded(low: float, high: float) -> Any:
    """A [low, high] pair type whose two ends each lie in [low, high]."""
    end = Annotated[StrictFloat, Field(ge=low, le=high)]
    return tuple[end, end]


def _check_range(name: str, bounds: tuple[float, float]) -> None:
    if bounds[0] > bounds[1]:
        raise ValueError(f"{name}: low {bounds[0]} must not exceed high {bounds[1]}")


class InitRanges(_Section):
    """Uniform sampling ranges [low, high] for the initial state, one draw per episode."""

    z0: _bounded(-1000.0, 1000.0) = Field((0.0, 0.0), description="spacing error z0 [m]")
    v_r0: _bounded(-100.0, 100.0) = Field((0.0, 0.0), description="relative speed [m/s]")
    v_e0: _bounded(0.0, 100.0) = Field((20.0, 20.0), description="ego speed [m/s]")

    @model_validator(mode="after")
    def _ordered(self) -> InitRanges:
        for name in ("z0", "v_r0", "v_e0"):
            _check_range(name, getattr(self, name))
        if self.v_e0[0] + self.v_r0[0] < 0:
            raise ValueError("v_e0 + v_r0 (the lead's speed) can be negative; raise the lows")
        return self


class InitialCondition(_Section):
    """The initial state x0 = (z0, v_r0, v_e0) (eq. 1); `ranges` samples it per episode."""

    z0: StrictFloat = Field(0.0, ge=-1000.0, le=1000.0, description="spacing error [m]")
    v_r0: StrictFloat = Field(0.0, ge=-100.0, le=100.0, description="relative speed [m/s]")
    v_e0: StrictFloat = Field(20.0, ge=0.0, le=100.0, description="ego speed [m/s]")
    ranges: InitRanges | None = None

    @model_validator(mode="after")
    def _lead_speed(self) -> InitialCondition:
        if self.v_e0 + self.v_r0 < 0:
            raise ValueError("v_e0 + v_r0 is the lead's speed and must be >= 0")
        return self


MAX_DELAY = 2.0
"""The longest input delay a plant, a training range or a shield bound may name [s]."""


class ActuatorConfig(_Section):
    """The ego's powertrain and brakes between the commanded u and the acceleration it achieves
    (`lqrl.envs.vehicle`): an input delay, a first-order lag tau, drive and brake gains, and the
    accelerations the actuator can reach. All at their ideal values (0, 0, 1, 1) the plant is
    the paper's: the commanded u is the acceleration of the same step.

    Typical values: brake-by-wire and powertrain lags of 0.2-0.5 s (Rajamani, Vehicle Dynamics
    and Control, 2nd ed., sec. 5.4 uses 0.5 s; Ploeg et al., IEEE ITSC 2011, identified 0.1 s on
    a drive-by-wire Toyota Prius), radar-to-actuator delays of 0.05-0.2 s (Ploeg et al. 2011:
    0.15 s), and a brake effectiveness that varies by tens of percent with load, pads and road
    (the shield's `bounds.brake_gain`). `a_min` is a car's full braking on dry asphalt (about
    1 g), `a_max` a passenger car's strongest acceleration at low speed."""

    tau: StrictFloat = Field(0.3, ge=0.0, le=5.0, description="first-order lag [s]")
    delay: StrictFloat = Field(0.1, ge=0.0, le=MAX_DELAY, description="input delay [s]")
    drive_gain: StrictFloat = Field(
        1.0, gt=0.0, le=5.0, description="achieved / commanded acceleration for u >= 0"
    )
    brake_gain: StrictFloat = Field(
        1.0, gt=0.0, le=5.0, description="achieved / commanded deceleration for u < 0"
    )
    a_min: StrictFloat = Field(
        -10.0, ge=-20.0, lt=0.0, description="the hardest braking the brakes reach [m/s^2]"
    )
    a_max: StrictFloat = Field(
        4.0,
        gt=0.0,
        le=20.0,
        description="the strongest acceleration the powertrain reaches [m/s^2]",
    )


class SensorsConfig(_Section):
    """The measurement errors of the gap, the relative speed and the ego speed the controller
    and the shield see (`lqrl.envs.vehicle.Sensors`): per step a Gaussian of standard deviation
    `gap`, `v_r`, `v_e`, truncated at `clip` of them, plus a constant `bias`. Drawn from each
    episode's own generator, so a run stays byte-reproducible. A long-range automotive radar
    resolves range to about 0.1-0.4 m and range rate to about 0.03-0.1 m/s (Continental ARS 408
    datasheet: +-0.40 m, +-0.1 km/h); wheel-speed odometry the ego speed to a few cm/s."""

    gap: StrictFloat = Field(0.1, ge=0.0, le=10.0, description="noise sigma of the gap d [m]")
    v_r: StrictFloat = Field(0.05, ge=0.0, le=10.0, description="noise sigma of v_r [m/s]")
    v_e: StrictFloat = Field(0.02, ge=0.0, le=10.0, description="noise sigma of v_e [m/s]")
    bias: tuple[
        Annotated[StrictFloat, Field(ge=-10.0, le=10.0)],
        Annotated[StrictFloat, Field(ge=-10.0, le=10.0)],
        Annotated[StrictFloat, Field(ge=-10.0, le=10.0)],
    ] = Field((0.0, 0.0, 0.0), description="constant errors of (d, v_r, v_e) [m, m/s, m/s]")
    clip: StrictFloat = Field(
        3.0, gt=0.0, le=10.0, description="truncation of the noise [standard deviations]"
    )


MAX_DELAY_STEPS = 400
"""The most plant steps an input delay may span: the command queue a plant carries."""


def check_delay_steps(name: str, delay: float, dt: float) -> None:
    """Refuse a delay [s] longer than `MAX_DELAY_STEPS` steps of dt [s]."""
    if delay / dt > MAX_DELAY_STEPS:
        raise ValueError(
            f"{name} {delay:g} s is {delay / dt:.0f} steps of dt {dt:g} s, more than the "
            f"{MAX_DELAY_STEPS} a plant's command queue holds"
        )


class PlantConfig(_Section):
    """The ACC plant (eq. 1-4), Euler-integrated at dt, with the ego vehicle's actuator and
    sensors (`actuator`, `sensors`; both ideal: the paper's plant)."""

    dt: StrictFloat = Field(0.05, gt=0.0, le=1.0, description="time step [s]")
    h: StrictFloat = Field(1.2, ge=0.0, le=10.0, description="time headway [s]")
    d0: StrictFloat = Field(5.0, ge=0.0, le=100.0, description="standstill distance [m]")
    u_min: StrictFloat = Field(-3.0, ge=-20.0, lt=0.0, description="braking limit [m/s^2]")
    u_max: StrictFloat = Field(3.0, gt=0.0, le=20.0, description="acceleration limit [m/s^2]")
    duration: StrictFloat = Field(30.0, gt=0.0, le=3600.0, description="episode length [s]")
    init: InitialCondition = InitialCondition()
    actuator: ActuatorConfig = ActuatorConfig()
    sensors: SensorsConfig = SensorsConfig()

    @model_validator(mode="after")
    def _consistent(self) -> PlantConfig:
        _check_duration("duration", self.duration, self.dt)
        lows = self.init.ranges
        z0 = lows.z0[0] if lows else self.init.z0
        v_e0 = lows.v_e0[0] if lows else self.init.v_e0
        check_initial_gap("init", z0, v_e0, self)
        act = self.actuator
        check_delay_steps("actuator.delay", act.delay, self.dt)
        if act.a_max < self.u_max or act.a_min > self.u_min:
            raise ValueError(
                f"actuator: reaches [{act.a_min:g}, {act.a_max:g}] m/s^2, less than the comfort "
                f"range [u_min, u_max] = [{self.u_min:g}, {self.u_max:g}] it is commanded in"
            )
        return self


def _check_duration(name: str, duration: float, dt: float) -> None:
    if duration < dt:
        raise ValueError(f"{name} {duration} s is shorter than one step dt {dt} s")
    check_steps(duration / dt, f"{name} {duration:g} s at plant.dt {dt:g} s")


def check_initial_gap(name: str, z0: float, v_e0: float, plant: PlantConfig) -> None:
    """The lowest initial gap d = z0 + d0 + h v_e0 (eq. 1) must be positive."""
    gap = z0 + plant.d0 + plant.h * v_e0
    if gap <= 0:
        raise ValueError(
            f"{name}: the initial gap d = z0 + d0 + h v_e0 = {gap:g} m must be > 0 "
            "(the episode would start collided)"
        )


def _episodes(default: int) -> Any:
    return Field(default, ge=1, le=4096, description="seeded episodes a comparison draws")


class HardBrakeConfig(_Section):
    """`hard-brake`: cruise, then brake to a stop at a constant, seeded deceleration."""

    decel: _bounded(0.1, 10.0) = Field((3.0, 5.0), description="deceleration range [m/s^2]")
    t_brake: _bounded(0.0, 3600.0) = Field((2.0, 10.0), description="braking onset range [s]")
    episodes: StrictInt = _episodes(8)

    @model_validator(mode="after")
    def _valid(self) -> HardBrakeConfig:
        _check_range("decel", self.decel)
        _check_range("t_brake", self.t_brake)
        return self


class EmergencyConfig(_Section):
    """`emergency`: both cars at a seeded `speed`, then the lead stops as hard as a car can.

    6-9 m/s^2 spans a car's full braking on dry asphalt (tyre grip 0.6-0.9 g); the lead's
    speed 10-35 m/s spans urban roads to motorways.
    """

    speed: _bounded(0.5, 60.0) = Field((10.0, 35.0), description="initial speed range [m/s]")
    decel: _bounded(0.1, 15.0) = Field((6.0, 9.0), description="deceleration range [m/s^2]")
    t_brake: _bounded(0.0, 3600.0) = Field((2.0, 10.0), description="braking onset range [s]")
    episodes: StrictInt = _episodes(16)

    @model_validator(mode="after")
    def _valid(self) -> EmergencyConfig:
        for name in ("speed", "decel", "t_brake"):
            _check_range(name, getattr(self, name))
        return self


class CutInConfig(_Section):
    """`cut-in`: both cars at a seeded `speed`, the lead on the `random` family's profile; at a
    seeded time in `t_cut` a vehicle enters the gap, which drops by a seeded share in `drop`,
    driving `dv` [m/s] faster than the lead it cut in front of (a seeded value in the range)."""

    speed: _bounded(0.5, 60.0) = Field((10.0, 35.0), description="initial speed range [m/s]")
    drop: _bounded(0.0, 0.95) = Field((0.3, 0.6), description="share of the gap lost")
    dv: _bounded(-10.0, 10.0) = Field((-2.0, 2.0), description="new lead's speed change [m/s]")
    t_cut: _bounded(0.0, 3600.0) = Field((2.0, 20.0), description="cut-in time range [s]")
    episodes: StrictInt = _episodes(16)

    @model_validator(mode="after")
    def _valid(self) -> CutInConfig:
        for name in ("speed", "drop", "dv", "t_cut"):
            _check_range(name, getattr(self, name))
        return self


class StopAndGoConfig(_Section):
    """`stop-and-go`: a smooth wave from the initial speed down to a stop and back."""

    accel: StrictFloat = Field(2.0, gt=0.0, le=5.0, description="peak |a_l| [m/s^2]")


class RandomLeadConfig(_Section):
    """`random`: a seeded sum of sinusoids, |a_l| <= a_max by construction."""

    a_max: StrictFloat = Field(1.5, gt=0.0, le=5.0, description="bound on |a_l| [m/s^2]")
    episodes: StrictInt = _episodes(8)
    n_modes: StrictInt = Field(4, ge=1, le=32, description="number of sinusoids")
    omega: _bounded(0.001, 10.0) = Field((0.05, 0.6), description="angular frequencies [rad/s]")

    @model_validator(mode="after")
    def _valid(self) -> RandomLeadConfig:
        _check_range("omega", self.omega)
        return self


class ScenarioConfig(_Section):
    """Which lead-vehicle profile drives the episodes (see `lqrl.envs.scenarios`)."""

    name: str = Field(
        "paper",
        min_length=1,
        description="registry name, 'ngsim', 'ngsim:<profile_id>' or a CSV path",
    )
    profile: str | None = Field(None, description="profile_id to pick from a CSV")
    seed: StrictInt = Field(0, ge=0, le=2**63 - 1, description="seed of random scenarios and init")
    hard_brake: HardBrakeConfig = HardBrakeConfig()
    stop_and_go: StopAndGoConfig = StopAndGoConfig()
    random: RandomLeadConfig = RandomLeadConfig()
    emergency: EmergencyConfig = EmergencyConfig()
    cut_in: CutInConfig = CutInConfig()


class ShieldBounds(_Section):
    """The plants the shield's guarantee holds for (`lqrl.shield.RobustBarrier`): every ego
    whose actuator lag is at most `tau` [s], input delay at most `delay` [s], brake gain at
    least `brake_gain` and drive gain at most `drive_gain`, and whose measurement errors stay
    within `gap` [m], `v_r` [m/s] and `v_e` [m/s] (the sensors' truncation times their sigma
    plus their bias). At their ideal values (0, 0, 1, 1, 0, 0, 0) the barrier is the one-step
    RSS distance of the ideal plant. A config whose plant lies outside its shield's bounds is
    refused: the guarantee would not hold for the car it runs on."""

    tau: StrictFloat = Field(0.0, ge=0.0, le=5.0, description="largest actuator lag [s]")
    delay: StrictFloat = Field(0.0, ge=0.0, le=MAX_DELAY, description="largest input delay [s]")
    brake_gain: StrictFloat = Field(
        1.0, gt=0.0, le=1.0, description="weakest brake gain (achieved / commanded)"
    )
    drive_gain: StrictFloat = Field(
        1.0, ge=1.0, le=5.0, description="strongest drive gain (achieved / commanded)"
    )
    gap: StrictFloat = Field(0.0, ge=0.0, le=50.0, description="largest gap error [m]")
    v_r: StrictFloat = Field(0.0, ge=0.0, le=50.0, description="largest v_r error [m/s]")
    v_e: StrictFloat = Field(0.0, ge=0.0, le=50.0, description="largest v_e error [m/s]")

    @property
    def ideal(self) -> bool:
        """Whether these are the ideal plant's bounds (the one-step barrier)."""
        return self == ShieldBounds()


ROBUST_BOUNDS = ShieldBounds(
    tau=0.5, delay=0.2, brake_gain=0.8, drive_gain=1.0, gap=1.5, v_r=0.9, v_e=0.3
)
"""The embedded default's bounds: brake-by-wire lags up to 0.5 s, radar-to-actuator delays up
to 0.2 s, brakes down to 80% of their nominal effect, and the errors of sensors with sigma
0.5 m (gap), 0.3 m/s (v_r) and 0.1 m/s (v_e) truncated at 3 sigma."""


class ShieldConfig(_Section):
    """The safety shield (`lqrl.shield.Shield`); off by default.

    Layered as production cars are: the controller keeps to the ACC's comfort range
    [plant.u_min, plant.u_max] (ISO 15622 caps automatic ACC braking at a few m/s^2), and the
    shield's collision barrier, an RSS-style safe distance (Shalev-Shwartz et al. 2017), may brake
    harder, down to `ego_decel`, only when the comfort range cannot keep the gap: automatic
    emergency braking (UN R152). `ego_decel` = 10 m/s^2 is the emergency command, about a
    car's full braking on dry asphalt (tyre grip about 0.8-1 g), of which brakes at 80% of their
    nominal effect (`bounds.brake_gain`) still achieve 8; `lead_decel` = 9 m/s^2 is the hardest
    a lead can brake there, the worst case the barrier assumes (RSS's a_max,brake). The
    barrier is invariant only when the lead is assumed to brake at least as hard as the ego
    can (`lead_decel` >= `ego_decel` x `bounds.brake_gain`). `bounds` names the plants the
    barrier holds for (`ShieldBounds`; None: the configured plant alone). `decrease` adds the
    Lyapunov decrease condition as a third constraint (it overrides any controller that does
    not meet it, safe or not). The first shield's behaviour is `ego_decel` = -plant.u_min,
    `lead_decel` = 5, `decrease` = true.
    """

    enabled: StrictBool = Field(False, description="switch the shield on (--shield)")
    d_min: StrictFloat = Field(2.0, gt=0.0, le=100.0, description="gap the barrier keeps [m]")
    lead_decel: StrictFloat = Field(
        9.0, gt=0.0, le=15.0, description="hardest lead braking the barrier assumes [m/s^2]"
    )
    ego_decel: StrictFloat = Field(
        10.0, gt=0.0, le=15.0, description="the ego's emergency braking command [m/s^2]"
    )
    decrease: StrictBool = Field(
        False, description="also enforce the Lyapunov decrease condition (overrides the policy)"
    )
    bounds: ShieldBounds | None = Field(
        ROBUST_BOUNDS,
        description="the plants the shield holds for (None: exactly the configured plant)",
    )


class LyapunovConfig(_Section):
    """The Lyapunov candidate and its penalty (eq. 5-8).

    The default candidate is the certified one: the paper's V counts the ego's kinetic energy, so
    V_dot <= -c V asks for braking whenever the car follows a moving lead (at z = v_r = 0 it
    needs u <= -c v_e / 2), and at lambda = 2 its penalty outweighs the tracking reward. The
    certified V = e^T P e on the errors is met by the LQR itself (see `lqrl.lyapunov`), so its
    penalty only adds where a policy departs from stable tracking.
    """

    candidate: Literal["paper", "certified"] = Field(
        "certified", description="V: the paper's (eq. 5) or the certified e^T P e"
    )
    beta: StrictFloat = Field(0.6, gt=0.0, le=100.0, description="weight of v_r^2 in V (eq. 5)")
    gamma: StrictFloat = Field(0.05, gt=0.0, le=100.0, description="weight of v_e^2 in V (eq. 5)")
    lam: StrictFloat = Field(2.0, ge=0.0, le=1e6, description="penalty strength lambda (eq. 8)")
    c: StrictFloat = Field(0.05, gt=0.0, le=100.0, description="decay rate c (eq. 7) [1/s]")
    shield: ShieldConfig = ShieldConfig()


class RewardConfig(_Section):
    """The per-step reward (eq. 9); a return is the plain sum of r_t over steps (no dt)."""

    w_z: StrictFloat = Field(1.0, ge=0.0, le=1e6, description="weight of z^2 [1/m^2]")
    w_a: StrictFloat = Field(0.1, ge=0.0, le=1e6, description="weight of u^2 [s^4/m^2]")
    w_j: StrictFloat = Field(0.0, ge=0.0, le=1e6, description="weight of (u - u_prev)^2 [s^4/m^2]")
    collision_penalty: StrictFloat = Field(
        1.0e4,
        ge=0.0,
        le=1e9,
        description="reward lost per step after a collision, so crashing never pays",
    )


class PIDGains(_Section):
    """PID on the spacing error z: u = kp z + ki int z dt + kd dz/dt, the derivative filtered.

    Tuned on the paper scenario and checked on the others; kd h must stay below 1 (the backward
    difference of z contains -h u_prev, eq. 2, a loop of gain kd h). `tf` is the derivative's
    first-order filter, D(s) = kd s / (1 + tf s) (Astrom and Murray, Feedback Systems, sec.
    10.5): without it (0) the difference quotient of a measured z carries the sensor noise
    divided by dt into u.
    """

    kp: StrictFloat = Field(3.0, ge=0.0, le=100.0, description="[1/s^2]")
    ki: StrictFloat = Field(0.2, ge=0.0, le=100.0, description="[1/s^3]")
    kd: StrictFloat = Field(0.5, ge=0.0, le=100.0, description="[1/s]")
    tf: StrictFloat = Field(0.5, ge=0.0, le=100.0, description="derivative filter [s]")


class CTHGains(_Section):
    """Constant-time-headway law u = k1 z + k2 v_r.

    The default is the textbook law u = (v_r + lambda_c z) / h (Rajamani, Vehicle Dynamics and
    Control, ch. 6) with lambda_c = 0.5 1/s at h = 1.2 s: then z_dot = -lambda_c z exactly.
    """

    k1: StrictFloat = Field(0.4167, ge=0.0, le=100.0, description="[1/s^2]")
    k2: StrictFloat = Field(0.8333, ge=0.0, le=100.0, description="[1/s]")


class ControllersConfig(_Section):
    """Gains of the classical controllers (the LQR's come from the Riccati equation)."""

    pid: PIDGains = PIDGains()
    cth: CTHGains = CTHGains()


class PolicyConfig(_Section):
    """The learned policy (section III-E): `quantum` (the VQC, eq. 14-15) or `mlp` (classical).

    Not in Table III; these defaults are what training needs (docs/reproducing.md). The inputs
    x = (z, v_r, v_e) are divided by `input_scale` before the tanh encoding phi = a tanh(x /
    scale): z and v_r on the scale of the errors that occur keep the encoding near-linear there,
    and a large v_e scale keeps the ego speed (20 m/s, not an error) from dominating the angles.
    The amplitude a = `encoding_scale` is pi/2 so the encoding cannot wrap: R_y(phi)|0> keeps
    phi/2 within (-pi/4, pi/4), where far too close and far too far are different states (at
    a = pi both ends reach R_y(+-pi), the same state, and a policy cannot brake at one and not
    the other). Large z and v_r scales (8 m, 8 m/s) with a large initial output scale s0 let the
    tanh of eq. 15 saturate sharply, nearer the LQR's clipped braking, and an `overshoot` of
    0.1 lets the quantum policy reach the limits (`lqrl.policies.base.squash`): eq. 15's tanh
    only tends to u_max, and where only u_max makes V fall, a policy short of it cannot be
    certified. The MLP keeps eq. 15 as it stands (overshoot 0), with which it tracks better
    and is certified (docs/concepts/stability.md); `head_overshoot` resolves the default.
    """

    kind: Literal["quantum", "mlp"] = Field(
        "quantum", description="the VQC policy (eq. 14-15) or the classical MLP"
    )
    input_scale: tuple[
        Annotated[StrictFloat, Field(gt=0.0, le=1e4)],
        Annotated[StrictFloat, Field(gt=0.0, le=1e4)],
        Annotated[StrictFloat, Field(gt=0.0, le=1e4)],
    ] = Field((8.0, 8.0, 100.0), description="scales of (z, v_r, v_e) [m, m/s, m/s]")
    n_layers: StrictInt = Field(2, ge=1, le=16, description="variational layers")
    entangler: Literal["ring", "linear", "none"] = Field(
        "ring", description="CNOTs of each layer: a ring, a line or none"
    )
    encoding_scale: StrictFloat = Field(
        math.pi / 2, gt=0.0, le=2.0 * math.pi, description="tanh amplitude of the angles [rad]"
    )
    init: Literal["linear", "random"] = Field(
        "linear", description="circuit start: linear response in (z, v_r), or uniform angles"
    )
    init_spread: StrictFloat = Field(
        0.05, ge=0.0, le=math.pi, description="noise on the start [rad]"
    )
    s0: StrictFloat = Field(5.0, ge=-100.0, le=100.0, description="initial output scale s (eq. 15)")
    b0: StrictFloat = Field(0.0, ge=-100.0, le=100.0, description="initial output bias b (eq. 15)")
    overshoot: StrictFloat | None = Field(
        None,
        ge=0.0,
        le=1.0,
        description="reach of eq. 15's tanh beyond the limits, clipped back (0 = eq. 15; "
        "None: 0.1 for quantum, 0 for mlp)",
    )
    hidden: tuple[Annotated[StrictInt, Field(ge=1, le=1024)], ...] = Field(
        (16,), max_length=8, description="mlp: hidden widths"
    )
    mlp_init_gain: StrictFloat = Field(
        1.0, gt=0.0, le=100.0, description="mlp: scale of the output layer's initial weights"
    )

    @property
    def head_overshoot(self) -> float:
        """`overshoot`, or where it is None the default for `kind`."""
        if self.overshoot is not None:
            return self.overshoot
        return 0.1 if self.kind == "quantum" else 0.0


class RegionConfig(_Section):
    """The Lyapunov condition on states sampled off the rollouts (`lqrl.train.objective`):
    each update draws `samples` states uniform over the shell {LO <= V <= HI} (`levels`, V the
    certified candidate) times the speeds `v_e` (`lqrl.verify.Condition.sample`) and subtracts
    from J `weight` times the mean of max(0, F), F the worst case over |a_l| <= a_max of
    V_dot + c V - sigma a_l^2 at the policy's clipped u (`lqrl.verify.Condition`, continuous).
    What `lqrl verify` proves on a level set, this asks of it during training, in the manner of
    the Lyapunov-risk losses of neural Lyapunov control. The default shell V <= 1.8 reaches just
    past the LQR's verified level on the default box (1.73): no controller within the plant's
    limits is certified much further, so asking more only trades tracking. With `policy.overshoot`
    it takes the default agent's set to the LQR's (docs/concepts/stability.md). `model`
    "certificate" asks instead the condition `lqrl verify` proves on this plant
    (`Experiment.certificate_condition`: on a lagging, delaying actuator the augmented
    candidate's, states drawn over its level sets with the actuator's state, `levels` in its V's
    units), of time model `kind`; `equilibrium` adds that weight times the mean of
    u(0, 0, v_e)^2 over the sampled speeds, the offset at the equilibrium that the excluded core
    must cover (docs/concepts/stability.md, "On the realistic car")."""

    weight: StrictFloat = Field(3.0, gt=0.0, le=1e9, description="weight of the term in J")
    samples: StrictInt = Field(1024, ge=1, le=65_536, description="states drawn per update")
    levels: _bounded(0.0, 1e6) = Field(
        (0.0, 1.8), description="the sampled shell {LO <= V <= HI} [V's units]"
    )
    v_e: _bounded(0.0, 100.0) = Field((5.0, 35.0), description="ego speeds sampled [m/s]")
    a_max: StrictFloat = Field(
        0.0, ge=0.0, le=20.0, description="lead acceleration bound |a_l| <= a_max [m/s^2]"
    )
    model: Literal["ideal", "certificate"] = Field(
        "ideal",
        description="the condition asked: the ideal plant's on (z, v_r), or the certificate's "
        "on the plant trained for (augmented with the actuator's state where it lags or delays)",
    )
    kind: Literal["continuous", "discrete"] = Field(
        "continuous", description="the condition's time model (discrete asks more)"
    )
    equilibrium: StrictFloat = Field(
        0.0,
        ge=0.0,
        le=1e9,
        description="weight of mean u(0, 0, v_e)^2 over the sampled speeds [s^4/m^2]",
    )

    @model_validator(mode="after")
    def _ordered(self) -> RegionConfig:
        _check_range("v_e", self.v_e)
        _check_range("levels", self.levels)
        if self.levels[1] <= 0:
            raise ValueError("levels: the shell must reach above V = 0 (HI > 0)")
        return self


class StringTermConfig(_Section):
    """String stability asked of the policy while it trains (`lqrl.train.string_term`): each
    update subtracts from J `weight` times max(0, sup over omega of |Gamma(exp(j omega dt))| - 1),
    Gamma the transfer of a predecessor's speed to its follower's through the policy linearised
    at its equilibrium of following at `v_e` (`lqrl.verify.string`), on the plant's actuator
    with its lag replaced by `tau` where given, at `rungs` input delays evenly from the plant's
    to `delay`: the term designs for a slower car than the one the episodes drive, so that the
    string holds up to that delay, each rung counting while the loop is stable there and a
    constant beyond. `points` angular frequencies, log-spaced up to pi / dt, carry the
    supremum."""

    weight: StrictFloat = Field(10.0, gt=0.0, le=1e9, description="weight of the term in J")
    v_e: StrictFloat = Field(20.0, gt=0.0, le=100.0, description="the equilibrium's speed [m/s]")
    delay: StrictFloat | None = Field(
        None, ge=0.0, le=MAX_DELAY, description="input delay designed for [s] (None: plant's)"
    )
    tau: StrictFloat | None = Field(
        None, ge=0.0, le=5.0, description="actuator lag designed for [s] (None: plant's)"
    )
    points: StrictInt = Field(240, ge=8, le=4096, description="frequencies of the supremum")
    rungs: StrictInt = Field(
        4, ge=1, le=64, description="delays tested, evenly from the plant's to `delay`"
    )


class MismatchRanges(_Section):
    """Domain randomisation of training episodes (`lqrl.envs.vehicle.EgoModel`): each episode
    draws its actuator lag, input delay and drive and brake gains uniformly from these ranges
    (the plant's sensors stay as configured). None of a field: the plant's own value."""

    tau: _bounded(0.0, 5.0) | None = Field(None, description="actuator lag range [s]")
    delay: _bounded(0.0, MAX_DELAY) | None = Field(None, description="input delay range [s]")
    drive_gain: _bounded(0.01, 5.0) | None = Field(None, description="drive gain range")
    brake_gain: _bounded(0.01, 5.0) | None = Field(None, description="brake gain range")

    @model_validator(mode="after")
    def _ordered(self) -> MismatchRanges:
        for name in ("tau", "delay", "drive_gain", "brake_gain"):
            bounds = getattr(self, name)
            if bounds is not None:
                _check_range(name, bounds)
        return self


class TrainConfig(_Section):
    """The training loop (section III-F): J(theta) = mean over episodes of sum_t r_t - sum_t
    L_stab,t (eq. 9-10), its gradient by `grad`, and an optimiser step per episode.

    One training episode is one update from a batch of `batch` rollouts simulated together,
    their initial states drawn from `init` (the evaluation keeps `plant.init`). With `mixture`
    the batch mixes scenarios, each its share of `batch` (recorded ones cut into windows of
    `duration`); without, every episode is the `scenario`'s. `barrier` weighs a collision-barrier
    term in J (`lqrl.train.objective`), `region` asks the Lyapunov condition of states sampled
    off the rollouts (`RegionConfig`) and `platoon` string stability (`StringTermConfig`).
    Table III's values (lr 0.02, 60 episodes, finite differences, plain gradient steps, eq. 16)
    are in configs/paper.json; these defaults are what reaching the LQR's return, and braking
    when the gap demands it, needs.
    """

    grad: GradMethod = Field(GradMethod.AUTOGRAD, description="gradient estimator of dJ/dtheta")
    episodes: StrictInt = Field(60, ge=1, le=1_000_000, description="training episodes (updates)")
    batch: StrictInt = Field(32, ge=1, le=65_536, description="rollouts per update")
    optimizer: Literal["adam", "sgd"] = Field(
        "adam", description="Adam, or plain gradient steps (the paper's eq. 16)"
    )
    lr: StrictFloat = Field(0.1, gt=0.0, le=100.0, description="learning rate alpha (eq. 16)")
    clip: StrictFloat | None = Field(
        100.0, gt=0.0, le=1e12, description="largest gradient norm (None: no clipping)"
    )
    fd_mode: Literal["central", "spsa"] = Field(
        "central", description="fd: every coordinate, or random simultaneous perturbations"
    )
    fd_step: StrictFloat = Field(1e-4, gt=0.0, le=1.0, description="fd: perturbation of theta")
    spsa_samples: StrictInt = Field(8, ge=1, le=4096, description="fd spsa: directions per update")
    init: InitRanges | None = Field(
        InitRanges(z0=(-6.0, 6.0), v_r0=(-5.0, 3.0), v_e0=(15.0, 25.0)),
        description="initial states of training episodes (None: plant.init)",
    )
    duration: StrictFloat | None = Field(
        10.0, gt=0.0, le=3600.0, description="training episode length [s] (None: plant's)"
    )
    mixture: dict[str, Annotated[StrictFloat, Field(gt=0.0, le=1e6)]] | None = Field(
        {"paper": 3.0, "random": 1.0},
        min_length=1,
        max_length=32,
        description="scenarios of the training episodes and their shares (None: scenario)",
    )
    barrier: StrictFloat = Field(
        0.0, ge=0.0, le=1e9, description="weight of the collision-barrier term in J [1/m^2]"
    )
    mismatch: MismatchRanges | None = Field(
        MismatchRanges(tau=(0.1, 0.5), delay=(0.0, 0.5)),
        description="vehicle parameters drawn per training episode (None: the plant's)",
    )
    region: RegionConfig | None = Field(
        RegionConfig(),
        description="the Lyapunov condition on sampled states (None: along rollouts only)",
    )
    platoon: StringTermConfig | None = Field(
        None, description="string stability asked of the policy in J (None: not asked)"
    )
    dtype: Literal["float32", "float64"] = Field(
        "float64", description="floating type of the policy and its rollouts"
    )
    seed: StrictInt = Field(
        0, ge=0, le=2**63 - 1, description="seed of initial weights and episodes"
    )


class NoiseConfig(_Section):
    """Noise channels of the policy circuit (`lqrl.quantum.noise.NoiseModel`): probabilities
    after every gate (depolarizing, amplitude damping, phase damping) and of misreading the
    measured wire."""

    depolarizing: StrictFloat = Field(0.0, ge=0.0, le=1.0, description="depolarizing p")
    amplitude_damping: StrictFloat = Field(0.0, ge=0.0, le=1.0, description="damping gamma")
    phase_damping: StrictFloat = Field(0.0, ge=0.0, le=1.0, description="dephasing lambda")
    readout: StrictFloat = Field(0.0, ge=0.0, le=1.0, description="readout flip probability")


class ExecutionConfig(_Section):
    """How the policy circuit is executed: exactly (the statevector) or as a device would run
    it, with `noise` (the density matrix) and `shots` (every <Z> estimated from that many
    measurements of the readout wire, `lqrl.quantum.shots`). It is not part of the policy: a
    trained agent runs under any execution, and `lqrl train` trains under the configured one.
    `seed` draws the shots of `simulate` and `compare`; training draws each update's from
    (train.seed, episode), so a resumed run draws what an unbroken one would. `backend` "aer"
    runs every control step's circuits on Qiskit Aer instead (`lqrl.quantum.aer`), to validate
    the native engine; it does not train."""

    noise: NoiseConfig | None = Field(None, description="noise channels (None: exact)")
    shots: StrictInt | None = Field(
        None, ge=1, le=MAX_SHOTS, description="measurements per circuit (None: exact <Z>)"
    )
    seed: StrictInt = Field(0, ge=0, le=2**63 - 1, description="seed of the shots")
    backend: Literal["lqrl", "aer"] = Field(
        "lqrl", description="lqrl's engine, or every circuit on Qiskit Aer (needs shots)"
    )

    @model_validator(mode="after")
    def _aer_samples(self) -> ExecutionConfig:
        if self.backend == "aer" and self.shots is None:
            raise ValueError("backend=aer samples every circuit: set execution.shots too")
        if self.backend == "aer" and self.shots is not None and self.shots > MAX_AER_SHOTS:
            raise ValueError(
                f"backend=aer keeps every shot's outcome: execution.shots {self.shots:,} is "
                f"more than the {MAX_AER_SHOTS:,} a circuit may have on Aer"
            )
        return self


class Config(_Section):
    """The whole configuration; `Config()` is the embedded default (see the module docstring)."""

    plant: PlantConfig = PlantConfig()
    scenario: ScenarioConfig = ScenarioConfig()
    lyapunov: LyapunovConfig = LyapunovConfig()
    reward: RewardConfig = RewardConfig()
    controllers: ControllersConfig = ControllersConfig()
    policy: PolicyConfig = PolicyConfig()
    train: TrainConfig = TrainConfig()
    execution: ExecutionConfig = ExecutionConfig()

    @model_validator(mode="after")
    def _cross_section(self) -> Config:
        kd, h = self.controllers.pid.kd, self.plant.h
        if kd * h >= 1.0:
            raise ValueError(
                f"controllers.pid.kd {kd} must be < 1 / plant.h = {1.0 / h:.4g} s^-1 (the "
                "derivative of z feeds back -h kd u_prev, which oscillates at gain >= 1)"
            )
        train = self.train
        if train.duration is not None and train.duration < self.plant.dt:
            raise ValueError(
                f"train.duration {train.duration} s is shorter than one step dt {self.plant.dt} s"
            )
        shield = self.lyapunov.shield
        if shield.ego_decel < -self.plant.u_min:
            raise ValueError(
                f"lyapunov.shield.ego_decel {shield.ego_decel} must be >= -plant.u_min "
                f"{-self.plant.u_min} (emergency braking is at least the comfort range's)"
            )
        bounds = resolved_bounds(self.plant, shield)
        weakest = bounds.brake_gain * shield.ego_decel
        if shield.lead_decel < weakest:
            raise ValueError(
                f"lyapunov.shield.lead_decel {shield.lead_decel} must be >= "
                f"lyapunov.shield.ego_decel {shield.ego_decel} x bounds.brake_gain "
                f"{bounds.brake_gain:g} = {weakest:g} (the barrier is only invariant when the "
                "lead is assumed to brake at least as hard as the ego's weakest emergency "
                "braking)"
            )
        if -self.plant.actuator.a_min < weakest:
            raise ValueError(
                f"plant.actuator.a_min {self.plant.actuator.a_min} must reach the shield's "
                f"emergency braking: <= -{weakest:g} m/s^2 (lyapunov.shield.ego_decel x "
                "bounds.brake_gain)"
            )
        if shield.bounds is not None:
            _check_within_bounds(self.plant, shield.bounds)
        if shield.decrease and not (bounds.ideal and _ideal(self.plant.actuator)):
            raise ValueError(
                "lyapunov.shield.decrease: the Lyapunov clamp sets this step's acceleration, "
                "which an actuator with lag or delay (or bounds allowing one) no longer does; "
                "use it with the ideal actuator and ideal bounds"
            )
        return self


def _ideal(actuator: ActuatorConfig) -> bool:
    return (actuator.tau, actuator.delay, actuator.drive_gain, actuator.brake_gain) == (0, 0, 1, 1)


def resolved_bounds(plant: PlantConfig, shield: ShieldConfig) -> ShieldBounds:
    """The shield's `bounds`, or where None the plant's own vehicle as bounds."""
    if shield.bounds is not None:
        return shield.bounds
    act = plant.actuator
    gap, v_r, v_e = sensor_errors(plant.sensors)
    return ShieldBounds(
        tau=act.tau,
        delay=act.delay,
        brake_gain=min(act.brake_gain, 1.0),
        drive_gain=max(act.drive_gain, 1.0),
        gap=gap,
        v_r=v_r,
        v_e=v_e,
    )


def sensor_errors(sensors: SensorsConfig) -> tuple[float, float, float]:
    """The largest measurement errors of (d, v_r, v_e) a plant's sensors make [m, m/s, m/s]:
    the truncation times sigma plus the bias."""
    sigmas = (sensors.gap, sensors.v_r, sensors.v_e)
    return tuple(  # type: ignore[return-value]
        sensors.clip * sigma + abs(bias) for sigma, bias in zip(sigmas, sensors.bias, strict=True)
    )


def _check_within_bounds(plant: PlantConfig, bounds: ShieldBounds) -> None:
    """Refuse a plant outside the plants its shield holds for (`ShieldBounds`)."""
    act, where = plant.actuator, "lyapunov.shield.bounds"
    outside = []
    if act.tau > bounds.tau:
        outside.append(f"tau {bounds.tau:g} < plant.actuator.tau {act.tau:g}")
    if act.delay > bounds.delay:
        outside.append(f"delay {bounds.delay:g} < plant.actuator.delay {act.delay:g}")
    if act.brake_gain < bounds.brake_gain:
        outside.append(
            f"brake_gain {bounds.brake_gain:g} > plant.actuator.brake_gain {act.brake_gain:g}"
        )
    if act.drive_gain > bounds.drive_gain:
        outside.append(
            f"drive_gain {bounds.drive_gain:g} < plant.actuator.drive_gain {act.drive_gain:g}"
        )
    for name, error in zip(("gap", "v_r", "v_e"), sensor_errors(plant.sensors), strict=True):
        if error > getattr(bounds, name) * (1 + 1e-12):
            outside.append(
                f"{name} {getattr(bounds, name):g} < the plant's largest {name} error "
                f"{error:g} (sensors.clip x sigma + bias)"
            )
    if outside:
        raise ValueError(
            f"{where}: the shield would not hold for the plant it runs on: {'; '.join(outside)}"
        )
