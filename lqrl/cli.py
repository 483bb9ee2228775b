"""The `lqrl` command line: one subcommand per job, each a thin layer over the Python API.

`main` is the one error boundary: bad input anywhere (arguments, config, CSV, checkpoints, a
path that cannot be read or written) and faults outside lqrl (a worker killed, a Ray cluster
that cannot be started or joined) end in one line of at most `MAX_MESSAGE` characters on stderr
and exit code 2, with nothing half-written (`lqrl.errors.user_message`); Ctrl-C stops the whole
command with exit code 130 and SIGTERM with 143, leaving the previous complete result in place;
anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from lqrl import __version__
from lqrl.errors import InputError, raise_terminated, shorten, user_message
from lqrl.files import atomic_path, check_outside

if TYPE_CHECKING:
    from lqrl.compare import Contender
    from lqrl.config import Config
    from lqrl.envs import Controller
    from lqrl.experiment import Experiment
    from lqrl.results import Verified
    from lqrl.verify import Box

MAX_MESSAGE = 300
"""The longest error line the command prints (a longer one is cut in the middle)."""


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Examples (the epilog) kept as written; every option's default shown where its help does
    not already say it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            "default" in text
            or not action.option_strings
            or default is None
            or default is False
            or default == []
            or default == argparse.SUPPRESS
        ):
            return text
        shown = ",".join(map(str, default)) if isinstance(default, list | tuple) else default
        return f"{text} (default: {str(shown).replace('%', '%%')})"


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (not usage text plus a line) with a "did you
    mean" for a near miss of a subcommand, option or choice, exit code 2, and a negative number
    in scientific notation (`--x -1e3 0 0`) is a value, not an option."""

    def __init__(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        kwargs.setdefault("formatter_class", _Formatter)
        super().__init__(*args, **kwargs)
        # argparse's own pattern (before Python 3.13) misses exponents.
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")
        self.argv: list[str] = []

    def parse_known_args(self, args=None, namespace=None):  # type: ignore[no-untyped-def]
        self.argv = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(args, namespace)

    def error(self, message: str) -> None:  # type: ignore[override]
        hint = _did_you_mean(self, message)
        self.exit(2, f"{self.prog}: error: {shorten(message + hint, MAX_MESSAGE)}\n")


def _options(parser: argparse.ArgumentParser) -> list[str]:
    return [o for a in parser._actions for o in a.option_strings if a.help != argparse.SUPPRESS]


def _did_you_mean(parser: _Parser, message: str) -> str:
    """A "; did you mean ...?" for a mistyped subcommand, choice, option or --set, else ""."""
    import difflib

    choice = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
    if choice:
        options = re.findall(r"'([^']*)'", choice.group(2))
        near = difflib.get_close_matches(choice.group(1), options, n=1, cutoff=0.5)
        return f"; did you mean {near[0]!r}?" if near else ""
    given = re.search(r"argument --set: expected KEY=VALUE, got '([^']*)'", message)
    if given:
        argv = parser.argv
        after = [argv[i + 1] for i in range(len(argv) - 1) if argv[i] == given.group(1)]
        value = after[0] if after and not after[0].startswith("--") else "VALUE"
        return f"; did you mean --set {given.group(1)}={value}?"
    # An option of no parser here: the top parser reports what a subcommand left over, so look
    # in that subcommand's options.
    sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
    where: argparse.ArgumentParser = parser
    if sub is not None:
        name = next((t for t in parser.argv if t in sub.choices), None)
        where = sub.choices[name] if name is not None else parser
    known = _options(where)
    hints = []
    for token in parser.argv:
        flag = token.split("=")[0]
        if flag.startswith("--") and flag not in known and not _is_deprecated(where, flag):
            near = difflib.get_close_matches(flag, known, n=1)
            if near:
                hints.append(f"{flag} -> {near[0]}")
    return f"; did you mean {', '.join(hints)}?" if hints else ""


def _is_deprecated(parser: argparse.ArgumentParser, flag: str) -> bool:
    return any(flag in a.option_strings for a in parser._actions)


class _Deprecated(argparse.Action):
    """An old spelling kept working: it extends (or sets) the new option's value and notes
    which spelling replaces it; `main` prints the notes once the command has succeeded, so a
    refusal stays one line."""

    def __init__(self, *args, new: str, split: bool = False, **kwargs) -> None:  # type: ignore[no-untyped-def]
        self.new, self.split = new, split
        super().__init__(*args, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):  # type: ignore[no-untyped-def]
        notes = getattr(namespace, "deprecated", [])
        namespace.deprecated = [
            *notes,
            f"{parser.prog}: {option_string} is deprecated; use {self.new}",
        ]
        if self.nargs in ("+", "*"):
            items = [v.strip() for v in values for v in (v.split(",") if self.split else [v])]
            setattr(namespace, self.dest, [*(getattr(namespace, self.dest) or []), *items])
        else:
            setattr(namespace, self.dest, values)


def _set_item(text: str) -> str:
    """--set: KEY=VALUE (the key is checked against the schema when the config is built)."""
    if "=" not in text or text.startswith("="):
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return text


SHIELD_HELP = (
    "the safety shield (`lqrl.shield`: the collision barrier and the emergency layer, robust to "
    "lyapunov.shield.bounds; the same as --set lyapunov.shield.enabled=true)"
)

AGENT_HELP = (
    "an agent: DIR/agent.pt, the run folder of `lqrl train` or `lqrl baseline`, or a population "
    "folder of `lqrl train --seeds` (every member); repeatable"
)


def _add_config(parser: argparse.ArgumentParser, default: str = "the embedded default") -> None:
    parser.add_argument("--config", metavar="FILE", help=f"JSON config file (default: {default})")
    parser.add_argument(
        "--set",
        action="append",
        type=_set_item,
        default=[],
        metavar="KEY=VALUE",
        help="override one config key, repeatable (every key: lqrl config keys)",
    )


def _add_agent(parser: argparse.ArgumentParser | argparse._ActionsContainer, **kwargs) -> None:  # type: ignore[no-untyped-def]
    parser.add_argument("--agent", action="append", metavar="PATH", help=AGENT_HELP, **kwargs)


def _bounded(
    cast: type, low: float, high: float | None = None, strict: bool = False
) -> Callable[[str], float]:
    """An argparse type: `cast` of the text, at least `low` (above it if `strict`), at most
    `high`; anything else is one line naming what is allowed."""
    kind = "an integer" if cast is int else "a number"
    allowed = f"{kind} {'>' if strict else '>='} {low}" + (
        f" and <= {high}" if high is not None else ""
    )

    def parse(text: str) -> float:
        try:
            value = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {allowed}, got {text!r}") from None
        if not math.isfinite(value) or value < low or (strict and value == low):
            raise argparse.ArgumentTypeError(f"expected {allowed}, got {value}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"expected {allowed}, got {value}")
        return value

    return parse


_positive_int = _bounded(int, 1)
_positive_float = _bounded(float, 0, strict=True)
_seed = _bounded(int, 0, 2**63 - 1)


def _workers(text: str) -> int | None:
    """--workers: "auto" (None: one per usable CPU) or an integer >= 1."""
    return None if text == "auto" else _bounded(int, 1)(text)  # type: ignore[return-value]


MAX_LEAD_ACCELERATION = 100.0
"""The largest --a-l-max [m/s^2] (10 g; a car brakes at about 1 g)."""

# What `lqrl qasm` writes grows as qubits x layers; these keep it to a few thousand lines.
MAX_QUBITS, MAX_LAYERS = 64, 1024

NOISE_HELP = (
    "noise of the policy circuit, e.g. depolarizing=0.01,readout=0.02 (channels: "
    "depolarizing, amplitude_damping, phase_damping, readout), or exact"
)

BACKEND_HELP = (
    "run the policy circuit on lqrl's engine or, to validate it, every circuit on Qiskit Aer "
    "(needs --shots; slow)"
)

SHOTS_HELP = (
    "estimate every <Z> of the policy circuit from N measurements (seeded by "
    "execution.seed; in training, per update), or exact"
)

_OVERWRITE = "replace the run --out holds, once the new one is complete"


def _agents(args: argparse.Namespace) -> list[str]:
    """The agents --agent names (`lqrl.compare.expand_agents`: a population folder stands for
    its members), checked, as strings."""
    from lqrl.compare import expand_agents

    return [str(a) for a in expand_agents(getattr(args, "agent", None) or [])]


def _member_names(agents: Sequence[str]) -> list[str]:
    """A folder name per agent: its run folder's name (seed-K for a population's members),
    numbered where two clash."""
    names = [Path(a).parent.name if Path(a).is_file() else Path(a).resolve().name for a in agents]
    return [n if names.count(n) == 1 else f"{n}-{i}" for i, n in enumerate(names)]


def _per_agent(
    command: Callable[[argparse.Namespace], int],
    into: Callable[[argparse.Namespace, str], str] | None = None,
) -> Callable[[argparse.Namespace], int]:
    """`command` for each agent --agent names: one agent runs as given; several (a repeated
    --agent, a population folder) run one after the other, each into --out/NAME
    (`_member_names`; `into` maps (args, NAME) to the --out of a command that writes a file)."""

    def run(args: argparse.Namespace) -> int:
        agents = _agents(args)
        if len(agents) <= 1:
            return command(argparse.Namespace(**{**vars(args), "agent": (agents or [None])[0]}))
        codes = []
        for agent, name in zip(agents, _member_names(agents), strict=True):
            one = argparse.Namespace(**{**vars(args), "agent": agent})
            out = getattr(args, "out", None)
            if into is not None:
                one.out = into(args, name)
            elif out is not None:
                one.out = str(Path(out) / name)
            print(f"lqrl {args.command}: --agent {agent}", file=sys.stderr, flush=True)
            codes.append(command(one))
        return max(codes)

    return run


# Frames past the plant's 20 steps per second only interpolate the log; this bounds their cost.
MAX_FPS = 120
_fps = _bounded(int, 1, MAX_FPS)


def _cmd_demo(args: argparse.Namespace) -> int:
    from lqrl.demo import run_demo

    run_demo(
        seed=args.seed,
        out=args.out,
        config=args.config,
        overrides=args.set,
        episodes=args.episodes,
        duration=args.duration,
        video=not args.no_video,
        overwrite=args.overwrite,
    )
    return 0


def _cmd_config(args: argparse.Namespace) -> int:
    import json

    from lqrl.config import apply_overrides, load_config
    from lqrl.config.keys import close_keys, config_keys

    if args.action == "keys":
        if args.agent is not None or args.config is not None or args.set:
            raise InputError(
                "config keys lists the schema; --agent, --config and --set are for show"
            )
        keys = config_keys()
        if args.prefix is not None:
            keys = [
                k for k in keys if k.path == args.prefix or k.path.startswith(args.prefix + ".")
            ]
            if not keys:
                near = close_keys(args.prefix)
                hint = f"; did you mean {' or '.join(near)}?" if near else ""
                raise InputError(f"config keys {args.prefix}: no such section or key{hint}")
        if args.json:
            rows = [
                {
                    "key": k.path,
                    "type": k.type,
                    "default": json.loads(k.default)
                    if k.default not in ("{...}", "(required)")
                    else k.default,
                    "doc": k.doc,
                }
                for k in keys
            ]
            print(json.dumps(rows, indent=2))
            return 0
        width = max(len(k.path) for k in keys)
        kind = max(len(k.type) for k in keys if not k.section)
        for k in keys:
            if k.section:
                print(f"{k.path:<{width}}  {'section':<{kind}}  {k.default:<10}  {k.doc}")
            else:
                print(f"{k.path:<{width}}  {k.type:<{kind}}  {k.default:<10}  {k.doc}")
        return 0
    if args.prefix is not None:
        raise InputError("config show prints the whole resolved config; give no section")
    if args.agent is not None and args.config is not None:
        raise InputError(
            "config show: --agent shows the agent's config, --config a file's: not both"
        )
    if args.agent is not None:
        from lqrl.compare import load_contenders

        agents = _agents(args)
        if len(agents) > 1:
            raise InputError(
                f"--agent: {len(agents)} agents; show one of them, e.g. --agent {agents[0]}"
            )
        (agent,) = load_contenders(agents)
        assert agent.trained is not None
        cfg = apply_overrides(agent.trained, args.set)
    else:
        cfg = load_config(args.config, args.set)
    print(json.dumps(cfg.model_dump(mode="json"), indent=2))
    return 0


def _cmd_qasm(args: argparse.Namespace) -> int:
    import torch

    from lqrl.quantum import VQC

    if args.agent is not None:
        from lqrl.agents import load_agent

        policy, _ = load_agent(args.agent)
        circuit = getattr(policy, "vqc", None)
        if not isinstance(circuit, VQC):
            raise InputError(f"--agent {args.agent}: a {type(policy).__name__} has no circuit")
    else:
        generator = torch.Generator().manual_seed(args.seed)
        circuit = VQC(n_qubits=args.qubits, n_layers=args.layers, generator=generator)
    if len(args.x) != circuit.n_qubits:
        raise InputError(
            f"--x: expected {circuit.n_qubits} values (one per qubit), got {len(args.x)}"
        )
    if not all(math.isfinite(v) for v in args.x):
        raise InputError(f"--x: values must be finite numbers, got {args.x}")
    text = circuit.to_qasm(torch.tensor(args.x), measure=args.measure)
    if args.transpile:
        from lqrl.quantum.hardware import transpile_qasm

        done = transpile_qasm(text, circuit.spec.readout, args.optimization_level, args.seed)
        text = f"// {done.summary()}\n{done.qasm}\n"
    sys.stdout.write(text)
    return 0


def _scenario_overrides(args: argparse.Namespace) -> list[str]:
    """--set, then --scenario, --profile and --shield as the config fields they stand for."""
    import json

    overrides = list(args.set)
    if args.scenario is not None:
        overrides.append(f"scenario.name={json.dumps(args.scenario)}")
    if args.profile is not None:
        overrides.append(f"scenario.profile={json.dumps(args.profile)}")
    if args.shield:
        overrides.append("lyapunov.shield.enabled=true")
    return [*overrides, *_execution(args)]


def _execution(args: argparse.Namespace) -> list[str]:
    """The --set overrides of --noise, --shots and --backend, where given."""
    backend = getattr(args, "backend", None)
    given = (getattr(args, "noise", None), getattr(args, "shots", None))
    return [v for v in given if v] + ([f"execution.backend={backend}"] if backend else [])


def _shots(text: str) -> str:
    """--shots: a count N >= 1 or 'exact', as the --set of execution.shots."""
    from lqrl.limits import MAX_SHOTS
    from lqrl.quantum.shots import shot_count

    try:
        shots = shot_count(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be an integer in [1, {MAX_SHOTS:.0e}] or exact, got {text!r}"
        ) from None
    return f"execution.shots={'null' if shots is None else shots}"


def _noise(text: str) -> str:
    """--noise: 'depolarizing=0.01,readout=0.02' or 'exact', as the --set of execution.noise."""
    import json

    if text.strip() in ("exact", "none"):
        return "execution.noise=null"
    from lqrl.quantum.noise import CHANNELS, NoiseModel

    try:
        model = NoiseModel.parse(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return "execution.noise=" + json.dumps({c: getattr(model, c) for c in CHANNELS})


def _csv(scenario: str | None) -> str | None:
    """The CSV file a --scenario names, if it names one."""
    return scenario if scenario is not None and Path(scenario).is_file() else None


def _cmd_controllers(args: argparse.Namespace) -> int:
    import json

    import torch

    from lqrl.config import load_config
    from lqrl.experiment import Experiment
    from lqrl.results import CONTROLLER_TABLE, evaluate, markdown

    experiment = Experiment(load_config(args.config, _scenario_overrides(args)))
    x0, lead = experiment.evaluation.draw(dtype=torch.float64)
    rows = evaluate(experiment.controllers(), experiment.plant, x0, lead, experiment.judges)
    table = markdown(rows, ("controller", *CONTROLLER_TABLE))
    sys.stdout.write((json.dumps(rows, indent=2) if args.json else table) + "\n")
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    import torch

    from lqrl.config import apply_overrides, load_config
    from lqrl.experiment import Experiment
    from lqrl.results import ANALYZE, text_view
    from lqrl.sim.run import simulate

    overrides = _scenario_overrides(args)
    if args.duration is not None:
        overrides.append(f"plant.duration={args.duration!r}")
    if args.seed is not None:
        overrides.append(f"scenario.seed={args.seed}")
    check_outside(args.out, [args.config, args.agent, _csv(args.scenario)])
    if args.agent is not None:
        from lqrl.compare import load_contenders

        (agent,) = load_contenders([args.agent])
        controller, trained = agent.controller, agent.trained
        # The agent's own config (plant, policy, candidate) unless a config file replaces it.
        if args.config is None:
            cfg = apply_overrides(trained, overrides)
        else:
            cfg = load_config(args.config, overrides)
        if cfg.policy != trained.policy:
            raise InputError(
                f"--agent {args.agent}: its policy is fixed by its checkpoint; the config asks "
                "for another (leave the policy section as the agent's)"
            )
        experiment = Experiment(cfg)
        controller = experiment.executed(controller)
        dtype, label = controller.dtype, agent.label
    else:
        experiment = Experiment(load_config(args.config, overrides))
        controller = experiment.controller(args.controller)
        dtype, label = torch.float64, args.controller
    result = simulate(
        controller,
        experiment,
        args.out,
        overwrite=args.overwrite,
        video=not args.no_video,
        fps=args.fps,
        dtype=dtype,
        label=label,
        overlay=None if args.overlay is None else experiment.controller(args.overlay),
        overlay_label="zero controller" if args.overlay == "zero" else str(args.overlay).upper(),
    )
    print(text_view(result.metrics, ANALYZE))
    print("wrote " + ", ".join(str(path) for path in result.paths.values()))
    return 0


def _plots_path(log: str) -> Path:
    """Where `analyze --plots` writes: beside the log, "<name>_log.csv" -> "<name>_plots.png"."""
    path = Path(log)
    return path.with_name(f"{path.stem.removesuffix('_log')}_plots.png")


def _cmd_analyze(args: argparse.Namespace) -> int:
    import json

    from lqrl.config import load_config
    from lqrl.experiment import Experiment
    from lqrl.results import ANALYZE, check_candidate, measure, text_view, write_plots
    from lqrl.sim import log_trajectory, read_log
    from lqrl.sim.run import run_title

    path = _plots_path(args.log)
    if args.plots and (path.exists() or path.is_symlink()) and not args.overwrite:
        raise InputError(f"{path}: exists; pass --overwrite to replace it with the log's plots")
    # The config the log was simulated with: --config, else the config.json `simulate` wrote
    # beside it, else the embedded default.
    traj = log_trajectory(read_log(args.log))
    beside = Path(args.log).with_name("config.json")
    experiment = Experiment(
        load_config(args.config or (beside if beside.is_file() else None), args.set)
    )
    check_candidate(traj, experiment.candidate, source=args.log)
    values = measure(traj, ANALYZE, experiment.judges)
    if args.plots:
        plant = experiment.config.plant
        try:
            # The log does not name its controller: the title names the log.
            write_plots(
                traj,
                path,
                title=run_title(Path(args.log).as_posix(), experiment),
                candidate=experiment.candidate,
                u_limits=(plant.u_min, plant.u_max),
            )
        except OSError as err:
            raise InputError(f"{path}: cannot write the plots ({err.strerror or err})") from None
        print(f"wrote {path}", file=sys.stderr)
    text = json.dumps(values, indent=2) if args.json else text_view(values, ANALYZE)
    sys.stdout.write(text + "\n")
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from lqrl.compare import (
        COLUMNS,
        classical_contenders,
        compare,
        load_contenders,
        parse_scenarios,
        seed_groups,
        seed_markdown,
        seed_statistics,
        write_comparison,
    )
    from lqrl.config import load_config
    from lqrl.experiment import Experiment
    from lqrl.files import open_run
    from lqrl.results import markdown

    # Everything that can be refused (config, agents, scenarios, the folder) is checked before
    # a rollout.
    scenarios = parse_scenarios(",".join(args.scenario or [DEFAULT_SCENARIOS["compare"]]))
    agents = args.agent or []
    check_outside(args.out, [args.config, *agents, *map(_csv, scenarios)])
    cfg = load_config(args.config, [*args.set, *_execution(args)])
    contenders = [*classical_contenders(Experiment(cfg)), *load_contenders(agents)]
    with open_run(args.out, "compare", overwrite=args.overwrite) as run:
        rows = compare(
            contenders,
            scenarios,
            cfg,
            shield=args.shield,
            episodes=args.eval_episodes,
            duration=args.duration,
            progress=True,
        )
        groups = seed_groups(contenders)
        seed_rows = seed_statistics(rows, groups)
        with run.staged() as stage:
            written = write_comparison(rows, stage.path, seed_rows, groups)
            names = [path.name for path in written.values()]
    print(markdown(rows, COLUMNS))
    if seed_rows:
        print("\nOver seeds (interquartile mean, 95% bootstrap interval):\n")
        print(seed_markdown(seed_rows))
    print("wrote " + ", ".join(str(Path(args.out) / name) for name in names), file=sys.stderr)
    return 0


def _range(limit: float, unit: str) -> Callable[[str], tuple[float, float]]:
    """An argparse type: 'LO:HI' -> (LO, HI), LO < HI, both within +-`limit` [`unit`]."""

    def parse(text: str) -> tuple[float, float]:
        low, sep, high = text.partition(":")
        try:
            bounds = (float(low), float(high))
        except ValueError:
            bounds = (math.nan, math.nan)
        if not sep or not all(abs(b) <= limit for b in bounds) or bounds[0] >= bounds[1]:
            raise argparse.ArgumentTypeError(
                f"expected LO:HI with LO < HI, both within +-{limit:g} {unit}, got {text!r}"
            )
        return bounds

    return parse


def _speeds(text: str) -> list[float]:
    """'10,20,30' -> [10.0, 20.0, 30.0], each in [0, 100] m/s, at most 6."""
    try:
        speeds = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        speeds = []
    if not 1 <= len(speeds) <= 6 or not all(0 <= v <= 100 for v in speeds):
        raise argparse.ArgumentTypeError(
            f"expected 1 to 6 comma-separated speeds in [0, 100] m/s, got {text!r}"
        )
    return speeds


def _cmd_policy_map(args: argparse.Namespace) -> int:
    import torch

    from lqrl.config import apply_overrides, load_config
    from lqrl.experiment import Experiment
    from lqrl.files import open_run, write_json
    from lqrl.results import map_grid, plot_policy_map, policy_map
    from lqrl.sim.stages import stages

    check_outside(args.out, [args.config, args.agent])
    if args.agent is not None:
        from lqrl.compare import load_contenders

        (agent,) = load_contenders([args.agent])
        controller, trained = agent.controller, agent.trained
        cfg = (
            apply_overrides(trained, args.set)
            if args.config is None
            else load_config(args.config, args.set)
        )
        label, dtype = agent.label, controller.dtype
    else:
        cfg = load_config(args.config, args.set)
        controller, label, dtype = None, args.controller, torch.float64
    experiment = Experiment(cfg)
    if controller is None:
        controller = experiment.controller(args.controller)
    plant = experiment.plant
    grid = map_grid(args.z, args.v_r)
    with (
        open_run(args.out, "policy-map", overwrite=args.overwrite) as run,
        run.staged() as stage,
        stages("policy-map", ["map", "plot"]) as stage_of,
    ):
        stage_of("map")
        frame = policy_map(
            controller,
            experiment.controller("lqr"),
            experiment.judges.certified,
            (plant.u_min, plant.u_max),
            args.v_e,
            grid,
            dtype,
        )
        stage_of("plot")
        plot_policy_map(frame, stage.path / "policy_map.png", (label, "LQR"))
        with atomic_path(stage.path / "policy_map.csv") as tmp:
            frame.to_csv(tmp, index=False)
        write_json(cfg.model_dump(mode="json"), stage.path / "config.json")
    for speed in args.v_e:
        part = frame[frame["v_e"] == speed]
        close = part[(part["z"] <= -10) & (part["v_r"] <= 0)]
        ours, lqr = part["decreasing"].mean(), part["decreasing_reference"].mean()
        print(
            f"v_e {speed:g} m/s: mean u where z <= -10 m, v_r <= 0: {close['u'].mean():+.2f} "
            f"m/s^2 (LQR {close['u_reference'].mean():+.2f}); certified decrease on "
            f"{ours:.0%} of the map (LQR {lqr:.0%})"
        )
    print(f"wrote {Path(args.out) / 'policy_map.png'}, {Path(args.out) / 'policy_map.csv'}")
    return 0


def _box(text: str) -> Box:
    """--box: 'z=LO:HI,v_r=LO:HI,v_e=LO:HI' (`lqrl.verify.Box.parse`)."""
    from lqrl.verify import Box

    try:
        return Box.parse(text)
    except InputError as err:
        raise argparse.ArgumentTypeError(str(err).removeprefix("--box ")) from None


def _cmd_sweep(args: argparse.Namespace) -> int:
    from lqrl.sweep import markdown, run_sweep

    def report(line: str) -> None:
        print(f"lqrl sweep: {line}", file=sys.stderr)

    result = run_sweep(
        args.spec,
        args.out,
        address=args.address,
        overwrite=args.overwrite,
        report=report,
        config=args.config,
        overrides=args.set,
    )
    print(markdown(result.spec, result.ranked), end="")
    print(f"ran {result.ran} trial(s), skipped {result.skipped} finished")
    return 0


def _cmd_robustness(args: argparse.Namespace) -> int:
    import pandas as pd

    from lqrl.agents import check_same_plant
    from lqrl.compare import load_contenders, parse_scenarios
    from lqrl.config import apply_overrides, load_config
    from lqrl.experiment import Experiment
    from lqrl.files import open_run, write_json
    from lqrl.mismatch import FIGURES as VEHICLE_FIGURES
    from lqrl.mismatch import mismatch_sweep, parse_mismatch
    from lqrl.robustness import (
        check_size,
        doubling,
        parse_noise_sweep,
        parse_shots,
        plot_robustness,
        robustness_markdown,
    )
    from lqrl.robustness import robustness as sweep

    sweeps = [parse_shots(args.shots_sweep)] if args.shots_sweep else []
    sweeps += [parse_noise_sweep(args.noise_sweep, args.points)] if args.noise_sweep else []
    if not sweeps and not args.mismatch:
        raise InputError("robustness: give --shots-sweep, --noise-sweep, --mismatch or several")
    check_size(sweeps, args.shot_seeds)
    check_outside(args.out, [args.config, args.agent])
    if args.agent is not None:
        (agent,) = load_contenders([args.agent])
        if sweeps and not hasattr(agent.controller, "vqc"):
            raise InputError(
                f"--agent {args.agent}: --shots-sweep and --noise-sweep sweep a circuit; this "
                "agent "
                "has none (--mismatch sweeps any controller)"
            )
        assert agent.trained is not None
        cfg = (
            apply_overrides(agent.trained, args.set)
            if args.config is None
            else load_config(args.config, args.set)
        )
        check_same_plant(f"--agent {args.agent}", agent.trained, cfg, "robustness")
        controller = agent.controller
    else:
        if sweeps:
            raise InputError(
                "--shots-sweep and --noise-sweep sweep a trained circuit: give --agent (a "
                "classical "
                "--controller takes --mismatch)"
            )
        cfg = load_config(args.config, args.set)
        controller = Experiment(cfg).controller(args.controller)
    axes = parse_mismatch(args.mismatch, args.points, cfg.plant.dt) if args.mismatch else []
    scenarios = parse_scenarios(",".join(args.scenario or [DEFAULT_SCENARIOS["robustness"]]))
    with open_run(args.out, "robustness", overwrite=args.overwrite) as run:
        parts, texts, notes = [], [], []
        if sweeps:
            device = sweep(agent, cfg, sweeps, args.shot_seeds, args.duration)
            parts.append(device)
            texts.append(robustness_markdown(device))
            notes += [f"{s.axis}: paper's RMSE_z {doubling(device, s.axis)}" for s in sweeps]
        if axes:
            vehicle = mismatch_sweep(
                controller, cfg, axes, args.shot_seeds, args.duration, scenarios=scenarios
            )
            parts.append(vehicle)
            texts.append(robustness_markdown(vehicle, scenarios, VEHICLE_FIGURES))
        table = pd.concat(parts, ignore_index=True)
        text = "\n\n".join(texts)
        with run.staged() as stage:
            table.to_csv(stage.path / "robustness.csv", index=False)
            (stage.path / "robustness.md").write_text(text + "\n" + "\n".join(notes) + "\n")
            if sweeps:
                plot_robustness(device, stage.path / "robustness.png")
            if axes:
                plot_robustness(vehicle, stage.path / "mismatch.png", scenarios, VEHICLE_FIGURES)
            write_json(cfg.model_dump(mode="json"), stage.path / "config.json")
    print(text)
    if notes:
        print("\n".join(notes))
    names = ["robustness.csv", "robustness.md"]
    names += ["robustness.png"] if sweeps else []
    names += ["mismatch.png"] if axes else []
    print(
        "wrote " + ", ".join(str(Path(args.out) / n) for n in [*names, "config.json"]),
        file=sys.stderr,
    )
    return 0


def _loaded_agents(args: argparse.Namespace) -> list[Contender]:
    """The agents of --agent (every member of a population) for a command that tables them."""
    from lqrl.compare import load_contenders

    return load_contenders(_agents(args))


def _agents_config(args: argparse.Namespace, agents: Sequence[Contender], command: str) -> Config:
    """The config of a command on `agents`: --config, else the first agent's own; --set on top;
    every agent checked to be trained on its plant."""
    from lqrl.agents import check_same_plant
    from lqrl.config import apply_overrides, load_config

    first = agents[0].trained
    assert first is not None
    cfg = (
        apply_overrides(first, args.set)
        if args.config is None
        else load_config(args.config, args.set)
    )
    for agent in agents:
        assert agent.trained is not None
        check_same_plant(f"--agent {agent.label}", agent.trained, cfg, command)
    return cfg


def _cmd_verify(args: argparse.Namespace) -> int:
    import json

    from tqdm import tqdm

    from lqrl.config import load_config
    from lqrl.experiment import Experiment
    from lqrl.files import open_run, write_json
    from lqrl.results import Verified, certificate_table
    from lqrl.verify import DEFAULT_BOX
    from lqrl.verify.region import DEFAULT_DEPTH

    box = DEFAULT_BOX if args.box is None else args.box
    depth = DEFAULT_DEPTH if args.depth is None else args.depth
    out = args.out if args.out is not None else ("runs/verify" if args.plot else None)
    if out is not None:
        check_outside(out, [args.config, *(args.agent or [])])
    if args.agent:
        agents = _loaded_agents(args)
        cfg = _agents_config(args, agents, "verify")
        contenders = [(a.label, Experiment(cfg).executed(a.controller)) for a in agents]
    else:
        cfg = load_config(args.config, args.set)
        contenders = []
    experiment = Experiment(cfg)
    if not args.agent:
        contenders.append((args.controller, experiment.controller(args.controller)))
    if args.controller != "lqr":
        contenders.append(("LQR", experiment.controller("lqr")))
    if args.a_l_max is None:
        a_l_max = experiment.lead_acceleration_bound()
        source = (
            f"the largest |a_l| the evaluation episodes' leads reach "
            f"(scenario {cfg.scenario.name}), rounded up to 0.1"
        )
    else:
        a_l_max, source = args.a_l_max, "--a-l-max"
    settings = dict(shield=args.shield, a_max=a_l_max, box=box, core=args.core, depth=depth)
    # The folder is checked (and locked) before anything is certified.
    folder = (
        contextlib.nullcontext()
        if out is None
        else open_run(out, "verify", overwrite=args.overwrite)
    )
    with folder as run:
        rows = [
            Verified(label, experiment.certify(controller, **settings))
            for label, controller in tqdm(
                contenders, desc="verify", unit="controller", disable=None, leave=False
            )
        ]
        # After the certificates, so that refused input stays one line.
        print(f"verify: |a_l| <= {a_l_max:g} m/s^2 ({source})", file=sys.stderr)
        report = {
            "box": box.text(),
            "a_l_max": {"value": a_l_max, "source": source},
            "plant": "ideal" if experiment.actuator.ideal else "augmented",
            "shield": args.shield,
            "rows": [
                {"controller": row.label, **{k: c.as_dict() for k, c in row.certificates.items()}}
                for row in rows
            ],
        }
        text = json.dumps(report, indent=2) + "\n" if args.json else certificate_table(rows)
        if run is None:
            sys.stdout.write(text)
            return 0
        with run.staged() as stage:
            write_json(report, stage.path / "certificate.json")
            write_json(cfg.model_dump(mode="json"), stage.path / "config.json")
            if args.plot:
                _certificate_plot(experiment, a_l_max, box, rows, contenders, stage.path, args)
    sys.stdout.write(text)
    names = ["certificate.json", "config.json"] + (["certificate.png"] if args.plot else [])
    print("wrote " + ", ".join(str(Path(out) / name) for name in names), file=sys.stderr)
    return 0


def _certificate_plot(
    experiment: Experiment,
    a_l_max: float,
    box: Box,
    rows: list[Verified],
    contenders: list[tuple[str, Controller]],
    folder: Path,
    args: argparse.Namespace,
) -> None:
    """certificate.png: each controller's decrease condition around its largest set."""
    import numpy as np

    from lqrl.control import VehicleLQRController
    from lqrl.results import condition_map, plot_certificates

    # A window around the largest set drawn, so an ellipse a few metres wide is not a sliver of
    # a 60 m box.
    reach = max(max(c.extent_z, c.extent_v_r / 2) for r in rows for c in r.certificates.values())
    z = np.linspace(max(box.z[0], -3 * reach), min(box.z[1], 3 * reach), 241)
    v_r = np.linspace(max(box.v_r[0], -6 * reach), min(box.v_r[1], 6 * reach), 161)
    speeds = np.linspace(*box.v_e, 3).tolist()
    condition = experiment.certificate_condition(a_l_max, "continuous")
    # The map samples the condition with the actuator at rest, where the augmented LQR's
    # memory is zero and its law a function of (z, v_r).
    contenders = [
        (name, c.at_rest() if isinstance(c, VehicleLQRController) else c) for name, c in contenders
    ]
    panels = [
        (
            row.label,
            condition_map(
                experiment.closed_loop(controller, args.shield),
                condition,
                speeds,
                z,
                v_r,
            ),
            row.certificates["continuous"],
        )
        for row, (_, controller) in zip(rows, contenders, strict=True)
    ]
    plot_certificates(panels, folder / "certificate.png")


def _cmd_margins(args: argparse.Namespace) -> int:
    import json

    from lqrl.config import load_config
    from lqrl.experiment import Experiment
    from lqrl.files import open_run, write_json
    from lqrl.results.margins import (
        margin_curves,
        margin_rows,
        margins_table,
        plot_margins,
        string_table,
    )

    out = args.out
    if out is not None:
        check_outside(out, [args.config, *(args.agent or [])])
    if args.agent:
        agents = _loaded_agents(args)
        cfg = _agents_config(args, agents, "margins")
        contenders = [(a.label, a.controller) for a in agents]
    else:
        cfg = load_config(args.config, args.set)
        contenders = []
    experiment = Experiment(cfg)
    if not args.agent:
        contenders.append((args.controller, experiment.controller(args.controller)))
    if args.controller != "lqr":
        contenders.append(("LQR", experiment.controller("lqr")))
    plant = experiment.plant_with(shield=False)
    rows = margin_rows(contenders, plant, args.v_e)
    if not args.no_verify:
        rows = [
            replace(row, a_l_max=experiment.verified_a_l_max(controller))
            for row, (_, controller) in zip(rows, contenders, strict=True)
        ]
    report = {
        "plant": {"actuator": cfg.plant.actuator.model_dump(), "dt": cfg.plant.dt},
        "v_e": args.v_e,
        "rows": [row.as_dict() for row in rows],
    }
    text = margins_table(rows) + "\nString stability (sup |Gamma| <= 1):\n\n" + string_table(rows)
    sys.stdout.write(json.dumps(report, indent=2) + "\n" if args.json else text)
    if out is None:
        return 0
    curves = margin_curves(contenders, plant.dynamics, plant.dt, plant.actuator, args.v_e)
    with open_run(out, "margins", overwrite=args.overwrite) as run, run.staged() as stage:
        write_json(report, stage.path / "margins.json")
        with atomic_path(stage.path / "margins.csv") as tmp:
            curves.to_csv(tmp, index=False)
        plot_margins(curves, stage.path / "margins.png", plant.actuator)
        write_json(cfg.model_dump(mode="json"), stage.path / "config.json")
    names = ("margins.json", "margins.csv", "margins.png", "config.json")
    print("wrote " + ", ".join(str(Path(out) / name) for name in names), file=sys.stderr)
    return 0


def _cmd_platoon(args: argparse.Namespace) -> int:
    from lqrl.agents import check_same_plant
    from lqrl.config import load_config
    from lqrl.experiment import Experiment
    from lqrl.sim.platoon import PlatoonSetup, run_platoon
    from lqrl.traffic.spec import parse_ranges, parse_spec

    specs = tuple(parse_spec(text) for text in args.controllers or ["lqr"])
    mismatch = parse_ranges(args.mismatch) if args.mismatch else None
    check_outside(args.out, [args.config, *args.agent, _csv(args.leader)])
    overrides = [*args.set, *([f"scenario.seed={args.seed}"] if args.seed is not None else [])]
    cfg = load_config(args.config, overrides)
    experiment = Experiment(cfg)
    agents = []
    if args.agent:
        from lqrl.compare import load_contenders

        for path in args.agent:
            (agent,) = load_contenders([path])
            if agent.trained is not None:
                check_same_plant(f"--agent {path}", agent.trained, cfg, "platoon")
            agents.append((agent.label, experiment.executed(agent.controller)))
    setup = PlatoonSetup(
        specs=specs,
        followers=args.followers,
        platoons=args.platoons,
        leader=args.leader,
        shield=args.shield,
        mismatch=mismatch,
        duration=args.duration,
        seed=0 if args.seed is None else args.seed,
    )
    result = run_platoon(
        experiment,
        setup,
        agents,
        args.out,
        overwrite=args.overwrite,
        video=not args.no_video,
        fps=args.fps,
        video_vehicles=args.video_vehicles,
    )
    print(result.paths["table"].read_text(encoding="utf-8"), end="")
    print("wrote " + ", ".join(str(path) for path in result.paths.values()), file=sys.stderr)
    return 0


def _cmd_traffic(args: argparse.Namespace) -> int:
    from lqrl.agents import check_same_plant
    from lqrl.config import load_config
    from lqrl.experiment import Experiment
    from lqrl.sim.traffic import TrafficSetup, run_traffic
    from lqrl.traffic.ring import Ring
    from lqrl.train import parse_seeds

    seeds = tuple(parse_seeds(args.seeds))
    files = [args.config, *args.agent]
    if args.network not in ("ring", "merge"):
        files += [args.network, args.routes]
    check_outside(args.out, files)
    cfg = load_config(args.config, args.set)
    experiment = Experiment(cfg)
    agents = []
    if args.agent:
        from lqrl.compare import load_contenders

        for path in args.agent:
            (agent,) = load_contenders([path])
            if agent.trained is not None:
                check_same_plant(f"--agent {path}", agent.trained, cfg, "traffic")
            agents.append((agent.label, experiment.executed(agent.controller)))
    try:
        ring = Ring(args.ring_length, args.ring_vehicles, perturbation=args.perturbation)
    except ValueError as err:
        raise InputError(f"--ring-length/--ring-vehicles: {err}") from None
    if args.warmup is not None and args.warmup >= args.duration:
        raise InputError(f"--warmup {args.warmup:g} must be shorter than --duration")
    setup = TrafficSetup(
        network=args.network,
        routes=args.routes,
        controlled=args.controlled,
        duration=args.duration,
        warmup=args.warmup,
        seeds=seeds,
        ring=ring,
        main_flow=args.main_flow,
        ramp_flow=args.ramp_flow,
        engine=args.engine,
        shield=args.shield,
        every=args.record_every,
    )
    result = run_traffic(experiment, setup, agents, args.out, overwrite=args.overwrite)
    print(result.paths["table"].read_text(encoding="utf-8"), end="")
    print("wrote " + ", ".join(str(path) for path in result.paths.values()), file=sys.stderr)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from lqrl.agents import load_agent
    from lqrl.export import (
        FORMATS,
        check,
        deployed_shield,
        evaluate,
        export,
        from_dict,
        policy_form,
    )

    agent = Path(args.agent)
    policy, config = load_agent(agent)
    shield = None
    if args.shield:
        shield = deployed_shield(config)
        if shield is None:
            raise InputError(
                f"--shield: {args.agent}'s config deploys no shield (lyapunov.shield.enabled is "
                "false); export without --shield, or train with the shield on"
            )
    out = Path(args.out if args.out is not None else f"policy{FORMATS[args.format]}")
    folder = agent if agent.is_dir() else agent.parent
    if out.resolve().parent == folder.resolve():
        raise InputError(
            f"--out {out}: a run folder holds only what lqrl wrote there; choose another --out"
        )
    if out.exists() and not args.overwrite:
        raise InputError(f"--out {out}: exists; give --overwrite to replace it")
    data = export(policy, args.format, source=str(args.agent), shield=shield)
    with atomic_path(out) as tmp:
        tmp.write_bytes(data)
    if args.format == "onnx":
        try:
            import numpy as np
            import onnxruntime
        except ImportError:
            run = None
        else:
            session = onnxruntime.InferenceSession(data, providers=["CPUExecutionProvider"])

            def run(x: np.ndarray) -> np.ndarray:
                return session.run(None, {"x": x})[0]

        how = "by onnxruntime"
    else:
        import json

        form = from_dict(json.loads(data)) if args.format == "json" else policy_form(policy)

        def run(x):  # type: ignore[no-untyped-def]
            return evaluate(form, x)

        how = "its coefficients, with numpy" if args.format == "c" else "with numpy"
    note = ""
    if run is not None:
        gap, outside = check(policy, run)
        note = (
            f"; evaluated {how}: max |u - policy| {gap:.1e} m/s^2 over 1e5 states of the "
            f"verifier's box, {outside:.1e} outside its enclosures"
        )
    carried = "no shield" if shield is None else "with the deployed robust shield"
    print(f"wrote {out} ({args.format}, {len(data):,} bytes; {carried}){note}", file=sys.stderr)
    return 0


def _cmd_baseline(args: argparse.Namespace) -> int:
    import time

    from lqrl.baselines.train import schedule, settings, train_baseline
    from lqrl.config import load_config

    began = time.perf_counter()
    check_outside(args.out, [args.config])
    cfg = load_config(args.config, args.set)
    plan = schedule(args.algo, settings(args.algo, args.n_envs), args.steps, args.eval_every)
    if plan["steps"] != args.steps:
        print(
            f"lqrl baseline: --steps {args.steps:,} runs {plan['steps']:,} env steps: SB3 learns "
            f"in whole rollouts of {plan['unit']:,} env steps",
            file=sys.stderr,
        )
    result = train_baseline(
        cfg,
        args.algo,
        args.steps,
        args.out,
        seed=args.seed,
        n_envs=args.n_envs,
        eval_every=args.eval_every,
        overwrite=args.overwrite,
    )
    last = result.curve.iloc[-1]
    print(
        f"{args.algo.upper()} after {int(last['env_steps']):,} env steps "
        f"({time.perf_counter() - began:.0f} s in all, {last['wall_s']:.0f} s of it training): "
        f"return {last['return']:.6g}, RMSE_z {last['rmse_z']:.4g} m, "
        f"hard-brake collisions {int(last['collisions'])}"
    )
    names = ("model.zip", "obs_norm.json", "learning_curve.csv", "baseline.json", "config.json")
    print("wrote " + ", ".join(str(Path(args.out) / name) for name in names))
    return 0


def _training_setup(args: argparse.Namespace, extra: list[str]) -> Config:
    """The resolved config of `train`/`gradcheck`: the file, else the run being resumed, else
    the embedded default; then --set and the command's own flags."""

    from lqrl.agents import load_checkpoint
    from lqrl.config import Config, apply_overrides, config_from_dict, load_config

    overrides = [*args.set, *extra]
    if args.config is not None:
        return load_config(args.config, overrides)
    if getattr(args, "resume", False):
        from lqrl.train import parse_seeds

        seeds = getattr(args, "seeds", None)
        member = "" if seeds is None else f"seed-{parse_seeds(seeds)[0]}"
        path = Path(args.out) / member / "agent.pt"
        saved = load_checkpoint(path)
        try:
            stored = config_from_dict(saved.config)
        except InputError as err:
            raise InputError(f"{path}: {err}") from None
        return apply_overrides(stored, overrides)
    return apply_overrides(Config(), overrides)


def _cmd_train(args: argparse.Namespace) -> int:
    import torch

    from lqrl.experiment import Experiment
    from lqrl.results import CONTROLLER_TABLE, markdown
    from lqrl.train import StopReason, evaluate_policy, parse_seeds, train

    extra = []
    for flag, key in (("grad", "grad"), ("episodes", "episodes"), ("seed", "seed")):
        value = getattr(args, flag)
        if value is not None:
            extra.append(f"train.{key}={value}")
    if args.fd_mode is not None:
        extra.append(f"train.fd_mode={args.fd_mode}")
    extra += _execution(args)
    check_outside(args.out, [args.config])
    if args.resume and args.overwrite:
        raise InputError("--resume continues the run in --out, --overwrite replaces it: not both")
    if args.seeds is not None and args.seed is not None:
        raise InputError("--seed trains one run, --seeds a population: not both")
    seeds = None if args.seeds is None else parse_seeds(args.seeds)
    if args.checkpoint_every is not None and seeds is None:
        raise InputError(
            "--checkpoint-every is for a population (--seeds); one run checkpoints every episode"
        )
    if args.workers is not None and seeds is None:
        raise InputError("--workers is for a population (--seeds); one run is one process")
    cfg = _training_setup(args, extra)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is available")
    if seeds is not None:
        return _train_population(args, cfg, seeds)
    result = train(cfg, args.out, resume=args.resume, overwrite=args.overwrite, device=args.device)
    if result.note is not None:
        print(f"lqrl train: {result.note}", file=sys.stderr)
    rows = evaluate_policy(result.policy, Experiment(cfg), args.device)
    print(markdown(rows, ("controller", *CONTROLLER_TABLE)))
    if result.stop is not StopReason.ALREADY_DONE:
        names = ("agent.npy", "agent.pt", "training_log.csv", "config.json")
        print("wrote " + ", ".join(str(Path(args.out) / name) for name in names))
    exits = {StopReason.INTERRUPTED: 130, StopReason.NOT_FINITE: 1}
    return exits.get(result.stop, 0)


def _train_population(args: argparse.Namespace, cfg: Config, seeds: list[int]) -> int:
    from lqrl.train import StopReason, train_population

    result = train_population(
        cfg,
        seeds,
        args.out,
        resume=args.resume,
        overwrite=args.overwrite,
        device=args.device,
        checkpoint_every=args.checkpoint_every or 10,
        workers=args.workers,
    )
    if result.note is not None:
        print(f"lqrl train: {result.note}", file=sys.stderr)
    print(result.markdown, end="")
    if result.stop is not StopReason.ALREADY_DONE:
        where = Path(args.out)
        print(f"wrote {where}/seed-K/ for {len(seeds)} seeds, {where}/population.csv and .md")
    exits = {StopReason.INTERRUPTED: 130, StopReason.NOT_FINITE: 1}
    return exits.get(result.stop, 0)


def _cmd_gradcheck(args: argparse.Namespace) -> int:
    import json

    import torch

    from lqrl.config import update_config
    from lqrl.experiment import Experiment
    from lqrl.train import Objective, compare_methods

    cfg = _training_setup(args, [f"train.seed={args.seed}"] if args.seed is not None else [])
    if cfg.execution.shots is not None or cfg.execution.backend != "lqrl":
        raise InputError(
            "gradcheck compares the exact gradients; leave execution.shots and "
            "execution.backend unset (train --grad param-shift --shots N trains under shots)"
        )
    # The training episodes, cut to --steps.
    short = update_config(
        cfg, {"train": {"duration": args.horizon * cfg.plant.dt}}, source="gradcheck --horizon"
    )
    experiment = Experiment(short)
    generator = torch.Generator().manual_seed(cfg.train.seed)
    policy = experiment.policy(dtype=torch.float64, generator=generator)
    x0, lead = experiment.training.draw(args.batch, generator, torch.float64)
    objective = Objective(
        experiment.plant_with(shield=False), experiment.training_barrier, cfg.train.barrier
    )
    rows = compare_methods(policy, objective, x0, lead, fd_step=cfg.train.fd_step)
    if args.json:
        print(json.dumps({"steps": lead.steps, "batch": args.batch, "rows": rows}, indent=2))
        return 0
    print(
        f"dJ/dtheta at the initial theta (P = {policy.n_params}), {args.batch} episodes x "
        f"{lead.steps} steps, float64; J = {rows[0]['J']:.6g}"
    )
    print(f"  {'method':<12} {'max rel diff':>12} {'|grad|':>10} {'wall s':>8} {'circuits':>10}")
    for row in rows:
        print(
            f"  {row['method']:<12} {row['max_rel_diff']:>12.2e} {row['grad_norm']:>10.4g} "
            f"{row['wall_s']:>8.3f} {row['circuit_evals']:>10}"
        )
    return 0


DEFAULT_SCENARIOS = {
    "compare": "paper,hard-brake,ngsim",
    "robustness": "paper,hard-brake,emergency",
}
"""The scenarios of `compare` and `robustness --mismatch` when no --scenario is given."""

EXAMPLES = {
    "demo": ["lqrl demo", "lqrl demo --episodes 5 --duration 10 --no-video --out runs/quick"],
    "config": ["lqrl config keys", "lqrl config keys train", "lqrl config show --set train.lr=0.3"],
    "qasm": ["lqrl qasm --x 0.1 -0.2 0.3", "lqrl qasm --agent runs/train --x 0 0 20 --measure"],
    "controllers": ["lqrl controllers", "lqrl controllers --scenario hard-brake --shield"],
    "simulate": [
        "lqrl simulate --controller lqr --scenario hard-brake",
        "lqrl simulate --agent runs/train --out runs/sim",
        "lqrl simulate --agent runs/seeds --no-video   # every member, into runs/sim/seed-K",
    ],
    "analyze": ["lqrl analyze runs/sim/simulation_log.csv --plots"],
    "compare": [
        "lqrl compare --agent runs/train",
        "lqrl compare --agent runs/seeds --agent runs/baseline --scenario paper --scenario ngsim",
    ],
    "policy-map": ["lqrl policy-map --agent runs/train", "lqrl policy-map --controller lqr"],
    "robustness": [
        "lqrl robustness --agent runs/train --shots-sweep 10,100,1000,exact",
        "lqrl robustness --controller lqr --mismatch tau=0:0.5 --scenario hard-brake",
    ],
    "sweep": [
        "lqrl sweep configs/sweeps/encoding-lr-grad.json",
        "lqrl sweep configs/sweeps/ring-penetration.json   # traffic: penetration x controller",
    ],
    "verify": ["lqrl verify --controller lqr", "lqrl verify --agent runs/train --shield --plot"],
    "margins": ["lqrl margins --controller lqr", "lqrl margins --agent runs/train --no-verify"],
    "baseline": ["lqrl baseline --algo sac --steps 20000 --out runs/sac"],
    "train": [
        "lqrl train --episodes 20 --out runs/train",
        "lqrl train --seeds 0:10 --out runs/seeds",
        "lqrl train --config configs/paper.json --grad fd --out runs/paper",
    ],
    "gradcheck": ["lqrl gradcheck", "lqrl gradcheck --horizon 100 --batch 8"],
    "export": ["lqrl export --agent runs/train --format onnx --out policy.onnx"],
    "platoon": [
        "lqrl platoon --followers 8 --controllers lqr --leader step:-5:2",
        "lqrl platoon --agent runs/train --controllers agent,idm,idm --shield --leader emergency",
    ],
    "traffic": [
        "lqrl traffic --network ring --duration 120",
        "lqrl traffic --network ring --controlled pi:1 --engine lqrl",
    ],
}
"""Short examples per subcommand, shown at the end of its --help."""

THREADS_HELP = (
    "torch's intra-op threads (default: $LQRL_THREADS, else 1: lqrl's small tensors run 3-4x "
    "faster on one thread than on two; `lqrl.threads`)"
)


def _subcommand(sub: argparse._SubParsersAction, name: str, text: str) -> argparse.ArgumentParser:
    """A subcommand with its one-line help, its examples as the epilog and --threads."""
    epilog = "examples:\n" + "\n".join(f"  {line}" for line in EXAMPLES[name])
    parser = sub.add_parser(name, help=text, description=text, epilog=epilog)
    parser.add_argument("--threads", type=_bounded(int, 1, 1024), metavar="N", help=THREADS_HELP)
    return parser


def _add_scenarios(parser: argparse.ArgumentParser, command: str) -> None:
    parser.add_argument(
        "--scenario",
        action="append",
        metavar="NAME",
        help="a scenario: a name (paper, hard-brake, stop-and-go, random, emergency, cut-in), "
        "ngsim[:ID] or a CSV path; repeatable, or comma-separated (default: "
        f"{DEFAULT_SCENARIOS[command]})",
    )
    parser.add_argument(
        "--scenarios",
        nargs="+",
        dest="scenario",
        action=_Deprecated,
        new="--scenario NAME (repeatable)",
        split=True,
        help=argparse.SUPPRESS,
    )


def _add_who(parser: argparse.ArgumentParser, controllers: Sequence[str]) -> None:
    who = parser.add_mutually_exclusive_group(required=True)
    _add_agent(who)
    who.add_argument("--controller", choices=controllers, help="a classical controller")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="lqrl",
        description=__doc__.splitlines()[0],
        epilog="every subcommand: lqrl SUBCOMMAND --help (with examples); every config key: "
        "lqrl config keys",
    )
    parser.add_argument("--version", action="version", version=f"lqrl {__version__}")
    sub = parser.add_subparsers(
        dest="command", required=True, parser_class=_Parser, metavar="SUBCOMMAND"
    )

    demo = _subcommand(
        sub, "demo", "the main job (make demo): train, simulate and compare, into runs/demo"
    )
    demo.add_argument("--seed", type=_seed, default=0, help="seed of every run")
    demo.add_argument("--out", default="runs/demo", help="output folder")
    demo.add_argument(
        "--episodes", type=_positive_int, help="training episodes of every run (default: each's)"
    )
    demo.add_argument(
        "--duration", type=_positive_float, help="seconds of every episode (default: each's)"
    )
    demo.add_argument("--no-video", action="store_true", help="skip the simulation videos")
    demo.add_argument("--overwrite", action="store_true", help=_OVERWRITE)
    _add_config(demo, "the embedded default; it replaces the default and MLP runs' config")
    demo.set_defaults(func=_cmd_demo)

    cfg = _subcommand(sub, "config", "every config key (type, default, doc) or the resolved config")
    cfg.add_argument(
        "action",
        choices=("keys", "show"),
        help="keys: list the keys; show: print the resolved config as JSON",
    )
    cfg.add_argument(
        "prefix", nargs="?", help="keys: only those under this section, e.g. train (default: all)"
    )
    cfg.add_argument(
        "--agent",
        action="append",
        metavar="PATH",
        help="show: the config of this agent (run folder or agent.pt), not the embedded default",
    )
    _add_config(cfg)
    cfg.add_argument("--json", action="store_true", help="keys: as JSON")
    cfg.set_defaults(func=_cmd_config)

    qasm = _subcommand(sub, "qasm", "OpenQASM 2.0 of the policy circuit bound to one input")
    qasm.add_argument(
        "--x",
        type=float,
        nargs="+",
        required=True,
        help="inputs, one per qubit (with --agent the state z, v_r, v_e [m, m/s, m/s])",
    )
    _add_agent(qasm)
    qasm.add_argument(
        "--qubits", type=_bounded(int, 1, MAX_QUBITS), default=3, help="qubits of a random circuit"
    )
    qasm.add_argument(
        "--layers", type=_bounded(int, 1, MAX_LAYERS), default=2, help="layers of a random circuit"
    )
    qasm.add_argument("--seed", type=_seed, default=0, help="seed of the random weights")
    qasm.add_argument("--measure", action="store_true", help="append a readout measurement")
    qasm.add_argument(
        "--transpile",
        action="store_true",
        help="transpile for a generic heavy-hex backend; print its depth and two-qubit gates",
    )
    qasm.add_argument(
        "--optimization-level",
        type=_bounded(int, 0, 3),
        default=3,
        help="qiskit's transpiler optimization level",
    )
    qasm.set_defaults(func=_per_agent(_cmd_qasm))

    ctl = _subcommand(sub, "controllers", "the classical controllers' table on a scenario")
    ctl.add_argument("--scenario", help="scenario name, ngsim[:ID] or CSV path (default: paper)")
    ctl.add_argument("--profile", help="profile_id to pick from a CSV or ngsim (default: all)")
    _add_config(ctl)
    ctl.add_argument("--shield", action="store_true", help=SHIELD_HELP)
    ctl.add_argument("--json", action="store_true", help="print the rows as JSON")
    ctl.set_defaults(func=_cmd_controllers)

    sim = _subcommand(sub, "simulate", "one run: log, plots, metrics and video of a controller")
    _add_who(sim, ("zero", "pid", "cth", "lqr"))
    sim.add_argument("--scenario", help="scenario name, ngsim[:ID] or CSV path (default: paper)")
    sim.add_argument("--profile", help="profile_id to pick from a CSV or ngsim (default: all)")
    sim.add_argument(
        "--duration",
        type=_positive_float,
        help="seconds of the episode (default: the config's plant.duration)",
    )
    sim.add_argument("--shield", action="store_true", help=SHIELD_HELP)
    sim.add_argument(
        "--seed", type=_seed, help="seed of what the scenario draws (default: scenario.seed)"
    )
    sim.add_argument(
        "--out", default="runs/sim", help="output folder (several agents: one folder each inside)"
    )
    sim.add_argument(
        "--overlay",
        choices=("zero", "pid", "cth", "lqr"),
        help="a classical controller on the same episode, dashed in the plots (default: none)",
    )
    sim.add_argument("--no-video", action="store_true", help="skip simulation_run.mp4")
    sim.add_argument("--overwrite", action="store_true", help=_OVERWRITE)
    sim.add_argument("--fps", type=_fps, default=20, help=f"video frame rate, 1..{MAX_FPS}")
    _add_config(sim, "the agent's own, else the embedded default")
    _add_execution(sim)
    sim.set_defaults(func=_per_agent(_cmd_simulate))

    ana = _subcommand(sub, "analyze", "Table I metrics of a simulation_log.csv")
    ana.add_argument("log", metavar="LOG.csv", help="a log written by `lqrl simulate`")
    ana.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    ana.add_argument("--plots", action="store_true", help="write the Fig. 4 plots beside the log")
    ana.add_argument(
        "--overwrite", action="store_true", help="with --plots: replace a plots file there"
    )
    _add_config(ana, "config.json beside the log, if any, else the embedded default")
    ana.set_defaults(func=_cmd_analyze)

    cmp = _subcommand(sub, "compare", "Table II: classical, DRL and LQRL agents side by side")
    _add_agent(cmp)
    cmp.add_argument(
        "--agents",
        nargs="+",
        dest="agent",
        action=_Deprecated,
        new="--agent PATH (repeatable)",
        help=argparse.SUPPRESS,
    )
    _add_scenarios(cmp, "compare")
    cmp.add_argument("--out", default="runs/compare", help="output folder")
    cmp.add_argument("--overwrite", action="store_true", help=_OVERWRITE)
    cmp.add_argument(
        "--shield",
        choices=("both", "off", "on"),
        default="both",
        help="rows without the safety shield, with it, or both (the shield: `lqrl.shield`)",
    )
    cmp.add_argument(
        "--eval-episodes",
        type=_positive_int,
        metavar="N",
        help="seeded evaluation episodes per synthetic scenario that draws any (default: each "
        "scenario's `episodes`: 8 for hard-brake and random, 16 for emergency and cut-in)",
    )
    cmp.add_argument(
        "--episodes",
        dest="eval_episodes",
        type=_positive_int,
        action=_Deprecated,
        new="--eval-episodes (--episodes means training episodes in train and demo)",
        help=argparse.SUPPRESS,
    )
    cmp.add_argument(
        "--duration",
        type=_positive_float,
        help="seconds of every synthetic episode (default: each scenario's)",
    )
    _add_config(cmp)
    _add_execution(cmp)
    cmp.set_defaults(func=_cmd_compare)

    pm = _subcommand(sub, "policy-map", "u over (z, v_r) at slices of v_e, beside the LQR's")
    _add_who(pm, ("zero", "cth", "lqr"))
    pm.add_argument(
        "--v-e", type=_speeds, default=[10.0, 20.0, 30.0], help="speeds [m/s] (default: 10,20,30)"
    )
    pm.add_argument(
        "--z",
        type=_range(1000.0, "m"),
        default=(-30.0, 30.0),
        help="z range LO:HI [m] (default: -30:30)",
    )
    pm.add_argument(
        "--v-r",
        type=_range(100.0, "m/s"),
        default=(-10.0, 10.0),
        help="v_r range LO:HI [m/s] (default: -10:10)",
    )
    pm.add_argument(
        "--out",
        default="runs/policy-map",
        help="output folder (several agents: one folder each inside)",
    )
    pm.add_argument("--overwrite", action="store_true", help=_OVERWRITE)
    _add_config(pm, "the agent's own, else the embedded default")
    pm.set_defaults(func=_per_agent(_cmd_policy_map))

    rob = _subcommand(
        sub,
        "robustness",
        "an agent's closed loop against shots, noise and vehicle mismatch, over seeds",
    )
    _add_who(rob, ("zero", "pid", "cth", "lqr"))
    rob.add_argument(
        "--mismatch",
        metavar="AXIS=LO:HI,...",
        help="vehicle parameters to sweep one at a time, --points values each, e.g. "
        "tau=0:0.5,delay=0:0.2,brake_gain=0.8:1.0 (axes: tau, delay, drive_gain, brake_gain, "
        "gap, v_r, v_e: the last three noise sigmas; default: none)",
    )
    _add_scenarios(rob, "robustness")
    rob.add_argument(
        "--shots-sweep",
        metavar="N,N,...",
        help="shot counts to sweep, e.g. 10,100,1000,10000,exact (default: none)",
    )
    rob.add_argument(
        "--shots",
        dest="shots_sweep",
        action=_Deprecated,
        new="--shots-sweep (--shots N sets one shot count elsewhere)",
        help=argparse.SUPPRESS,
    )
    rob.add_argument(
        "--noise-sweep",
        metavar="CHANNEL=LO:HI",
        help="one channel's strengths, e.g. depolarizing=0:0.1 (--points of them) or "
        "depolarizing=0,0.01,0.05 (default: none)",
    )
    rob.add_argument(
        "--points", type=_bounded(int, 2, 50), default=6, help="values of each LO:HI range"
    )
    rob.add_argument(
        "--shot-seeds",
        type=_bounded(int, 1, 100),
        default=3,
        metavar="N",
        help="seeds per setting (shots and sensor noise)",
    )
    rob.add_argument(
        "--seeds",
        dest="shot_seeds",
        type=_bounded(int, 1, 100),
        action=_Deprecated,
        new="--shot-seeds N (--seeds A:B names a population in train)",
        help=argparse.SUPPRESS,
    )
    rob.add_argument(
        "--duration", type=_positive_float, help="seconds of every episode (default: each's)"
    )
    rob.add_argument(
        "--out",
        default="runs/robustness",
        help="output folder (several agents: one folder each inside)",
    )
    rob.add_argument("--overwrite", action="store_true", help=_OVERWRITE)
    _add_config(rob, "the agent's own, else the embedded default")
    rob.set_defaults(func=_per_agent(_cmd_robustness))

    sw = _subcommand(
        sub, "sweep", "config fields x seed populations on Ray: sweep.csv, sweep.md, sweep.png"
    )
    sw.add_argument("spec", help="the sweep spec (JSON; e.g. configs/sweeps/*.json)")
    sw.add_argument(
        "--address",
        help="join a running Ray cluster: auto or ray://HOST:PORT (default: start a local one "
        "with this machine's CPUs, on loopback)",
    )
    sw.add_argument("--out", help="sweep folder (default: runs/sweeps/NAME); reruns skip finished")
    sw.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the sweep of another spec --out holds (the trials both share are kept)",
    )
    _add_config(
        sw, "the spec's `config`, else the embedded default; --set comes after the spec's `set`"
    )
    sw.set_defaults(func=_cmd_sweep)

    ver = _subcommand(
        sub, "verify", "a sound certificate: the largest sublevel set where V's decrease holds"
    )
    _add_who(ver, ("zero", "cth", "lqr"))
    ver.add_argument(
        "--a-l-max",
        type=_bounded(float, 0, MAX_LEAD_ACCELERATION),
        default=None,
        metavar="A",
        help="the lead's acceleration bound |a_l| <= A [m/s^2] (default: the largest the "
        "evaluation episodes' leads reach, rounded up to 0.1; 1.3 for the paper's lead)",
    )
    ver.add_argument(
        "--box",
        type=_box,
        help="the states: z=LO:HI,v_r=LO:HI,v_e=LO:HI [m, m/s, m/s] (default: "
        "z=-30:30,v_r=-10:10,v_e=5:35)",
    )
    ver.add_argument(
        "--core",
        type=_positive_float,
        help="the level V < CORE around the equilibrium left out (default: "
        "lqrl.verify.Condition.default_core)",
    )
    ver.add_argument(
        "--depth",
        type=_bounded(int, 1, 80),
        help="splits of a cell before it counts as unresolved (default: "
        "lqrl.verify.region.DEFAULT_DEPTH, 36)",
    )
    ver.add_argument("--shield", action="store_true", help="verify behind " + SHIELD_HELP)
    ver.add_argument("--json", action="store_true", help="print the certificates as JSON")
    ver.add_argument(
        "--plot", action="store_true", help="draw certificate.png (into --out, default runs/verify)"
    )
    ver.add_argument(
        "--out",
        help="write certificate.json, config.json (and the plot) here (default: print only)",
    )
    ver.add_argument("--overwrite", action="store_true", help=_OVERWRITE)
    _add_config(ver, "the agent's own, else the embedded default")
    ver.set_defaults(func=_cmd_verify)

    mar = _subcommand(
        sub,
        "margins",
        "delay, lag and gain margins of a closed loop by linear analysis, checked by "
        "simulation, beside the LQR's",
    )
    _add_who(mar, ("zero", "pid", "cth", "lqr"))
    mar.add_argument(
        "--v-e",
        type=_bounded(float, 0.5, 100.0),
        default=20.0,
        help="the speed of the equilibrium [m/s] (default 20)",
    )
    mar.add_argument(
        "--no-verify",
        action="store_true",
        help="skip the largest |a_l| with a verified set (a certificate per bisection step)",
    )
    mar.add_argument("--json", action="store_true", help="print the margins as JSON")
    mar.add_argument(
        "--out",
        help="write margins.json, margins.csv, margins.png and config.json here (default: "
        "print only)",
    )
    mar.add_argument("--overwrite", action="store_true", help=_OVERWRITE)
    _add_config(mar, "the agent's own, else the embedded default")
    mar.set_defaults(func=_cmd_margins)

    pl = _subcommand(
        sub,
        "platoon",
        "strings of vehicles behind a leader: string stability, time-space diagram, video",
    )
    pl.add_argument(
        "--followers",
        type=_bounded(int, 1, 10_000),
        default=8,
        help="followers per platoon (default 8)",
    )
    pl.add_argument(
        "--controllers",
        action="append",
        metavar="SPEC",
        help="who drives which follower, e.g. lqr, agent,idm (alternating), agent,idm,idm, "
        "lqr=0.7,idm=0.3 (shares), idm[reaction=0.6], lqr[tau=0.5]; names zero, pid, cth, lqr, "
        "idm, agent, agent2...; repeat for several strings in one run (default: lqr)",
    )
    pl.add_argument(
        "--agent",
        action="append",
        default=[],
        metavar="DIR",
        help="a trained agent (DIR or DIR/agent.pt, or an SB3 baseline run): agent, then agent2...",
    )
    pl.add_argument(
        "--leader",
        default="paper",
        help="the leaders' profile: a scenario (paper, hard-brake, stop-and-go, random, "
        "emergency, ngsim[:ID], a CSV), step:DV:RATE[:T0] or sine:OMEGA[:AMP] (default: paper)",
    )
    pl.add_argument(
        "--platoons",
        type=_bounded(int, 1, 10_000),
        default=1,
        help="platoons per string (default 1)",
    )
    pl.add_argument("--shield", action="store_true", help="every vehicle behind its shield")
    pl.add_argument(
        "--mismatch",
        metavar="AXIS=LO:HI,...",
        help="each follower draws these vehicle settings uniformly, e.g. tau=0.2:0.5,delay=0:0.2 "
        "(axes: tau, delay, drive_gain, brake_gain, gap, v_r, v_e; default: the plant's own)",
    )
    pl.add_argument("--duration", type=_positive_float, default=60.0, help="seconds (default 60)")
    pl.add_argument(
        "--seed",
        type=_seed,
        help="seed of the vehicles' draws and the scenario (default: the config's scenario.seed)",
    )
    pl.add_argument("--out", default="runs/platoon", help="output folder (default: runs/platoon)")
    pl.add_argument("--overwrite", action="store_true", help=_OVERWRITE)
    pl.add_argument("--no-video", action="store_true", help="skip platoon.mp4")
    pl.add_argument(
        "--fps", type=_fps, default=20, help=f"video frame rate, 1..{MAX_FPS} (default 20)"
    )
    pl.add_argument(
        "--video-vehicles",
        type=_bounded(int, 1, 100),
        default=16,
        help="followers the video shows per string (default 16)",
    )
    _add_config(pl)
    pl.set_defaults(func=_cmd_platoon)

    tf = _subcommand(
        sub,
        "traffic",
        "traffic in SUMO (ring, on-ramp merge, your network) with vehicles lqrl controls",
    )
    tf.add_argument(
        "--network",
        default="ring",
        help="ring (Sugiyama's ring road), merge (a highway with an on-ramp) or a .net.xml "
        "(with --routes) (default ring)",
    )
    tf.add_argument("--routes", help="the route file of a --network FILE (default: none)")
    tf.add_argument(
        "--controlled",
        metavar="SPEC",
        help="who lqrl drives: DRIVER[:COUNT|=SHARE|@ID+ID],... e.g. agent (one vehicle), "
        "lqr:4, pi=0.1 (a penetration rate), followerstopper[U=4]@v03 (default: none, all "
        "human)",
    )
    tf.add_argument(
        "--agent",
        action="append",
        default=[],
        metavar="DIR",
        help="a trained agent (DIR or DIR/agent.pt, or an SB3 baseline run): agent, then agent2...",
    )
    tf.add_argument("--duration", type=_positive_float, default=300.0, help="seconds (default 300)")
    tf.add_argument(
        "--warmup",
        type=_bounded(float, 0),
        help="seconds of transient left out of the figures (default: half the run)",
    )
    tf.add_argument("--seeds", default="0", metavar="A:B|K,L,...", help="seeds (default 0)")
    tf.add_argument(
        "--engine",
        choices=("sumo", "lqrl"),
        default="sumo",
        help="run in SUMO or, for the ring, in lqrl's own simulator (default sumo)",
    )
    tf.add_argument(
        "--ring-length", type=_positive_float, default=230.0, help="ring [m] (default 230)"
    )
    tf.add_argument(
        "--ring-vehicles",
        type=_bounded(int, 2, 10_000),
        default=22,
        help="ring vehicles (default 22)",
    )
    tf.add_argument(
        "--perturbation",
        type=_bounded(float, 0),
        default=1.0,
        help="each ring vehicle's start moved by up to this [m] (default 1)",
    )
    tf.add_argument(
        "--main-flow",
        type=_bounded(float, 0, 10_000),
        default=1800.0,
        help="merge: veh/h (default 1800)",
    )
    tf.add_argument(
        "--ramp-flow",
        type=_bounded(float, 0, 5_000),
        default=300.0,
        help="merge: ramp veh/h (default 300)",
    )
    tf.add_argument("--shield", action="store_true", help="lqrl's vehicles behind their shield")
    tf.add_argument(
        "--record-every",
        type=_bounded(int, 1, 10_000),
        default=1,
        help="record vehicles every N steps; braking events need 1 (default 1)",
    )
    tf.add_argument("--out", default="runs/traffic", help="output folder (default: runs/traffic)")
    tf.add_argument("--overwrite", action="store_true", help=_OVERWRITE)
    _add_config(tf)
    tf.set_defaults(func=_cmd_traffic)

    bl = _subcommand(
        sub, "baseline", "train a Stable-Baselines3 agent (SAC, TD3, PPO) on lqrl/ACC-v0"
    )
    bl.add_argument("--algo", choices=("sac", "td3", "ppo"), required=True, help="the algorithm")
    bl.add_argument(
        "--steps",
        type=_bounded(int, 1, 100_000_000),
        default=200_000,
        help="env steps, rounded up to whole rollouts of --n-envs episodes (PPO: of n_steps "
        "x n_envs)",
    )
    bl.add_argument("--seed", type=_seed, default=0, help="seed of the agent and its episodes")
    bl.add_argument(
        "--n-envs",
        type=_bounded(int, 1, 65_536),
        help="episodes stepped together (default: the shipped settings')",
    )
    bl.add_argument(
        "--eval-every",
        type=_positive_int,
        help="env steps between evaluations (default: 5%% of --steps)",
    )
    bl.add_argument("--out", default="runs/baseline", help="run folder")
    bl.add_argument("--overwrite", action="store_true", help=_OVERWRITE)
    _add_config(bl)
    bl.set_defaults(func=_cmd_baseline)

    tr = _subcommand(sub, "train", "train the policy: agent.npy, agent.pt, training_log.csv")
    _add_config(tr, "the embedded default; with --resume, the run's own")
    tr.add_argument(
        "--grad",
        choices=("fd", "param-shift", "autograd"),
        help="gradient method (default: train.grad, autograd)",
    )
    tr.add_argument(
        "--fd-mode",
        choices=("central", "spsa"),
        help="fd: all coordinates or SPSA (default: train.fd_mode, central)",
    )
    tr.add_argument(
        "--episodes",
        type=_positive_int,
        help="training episodes, one update each (default: train.episodes, 60)",
    )
    tr.add_argument("--seed", type=_seed, help="seed of the run (default: train.seed, 0)")
    tr.add_argument(
        "--seeds",
        metavar="A:B|K,L,...",
        help="train a population in one batched run, one member per seed (A:B: A to B-1); "
        "--out then holds seed-K/ per member, population.csv and population.md (default: one run)",
    )
    tr.add_argument(
        "--checkpoint-every",
        type=_positive_int,
        metavar="N",
        help="with --seeds: write the members' files every N episodes (default 10)",
    )
    tr.add_argument(
        "--workers",
        type=_workers,
        metavar="N|auto",
        default="auto",
        help="with --seeds: processes that share the members, the same results with any "
        "number (default auto: one per usable CPU; one on cuda)",
    )
    tr.add_argument("--out", default="runs/train", help="run folder")
    tr.add_argument(
        "--device", choices=("cpu", "cuda"), default="cpu", help="where the rollouts run"
    )
    tr.add_argument("--resume", action="store_true", help="continue the run in --out")
    tr.add_argument("--overwrite", action="store_true", help=_OVERWRITE)
    _add_execution(tr, backend=False)
    tr.set_defaults(func=_cmd_train)

    gc = _subcommand(sub, "gradcheck", "dJ/dtheta by autograd, param-shift and fd side by side")
    _add_config(gc)
    gc.add_argument(
        "--horizon",
        type=_positive_int,
        default=40,
        metavar="STEPS",
        help="episode length in plant steps",
    )
    gc.add_argument(
        "--steps",
        dest="horizon",
        type=_positive_int,
        action=_Deprecated,
        new="--horizon (--steps counts env steps in baseline)",
        help=argparse.SUPPRESS,
    )
    gc.add_argument("--batch", type=_positive_int, default=4, help="episodes")
    gc.add_argument(
        "--seed", type=_seed, help="seed of theta and the episodes (default: train.seed, 0)"
    )
    gc.add_argument("--json", action="store_true", help="print the rows as JSON")
    gc.set_defaults(func=_cmd_gradcheck)

    ex = _subcommand(
        sub,
        "export",
        "the trained policy as ONNX, one C file or JSON coefficients (with --shield, the "
        "deployed shield beside it in C and JSON)",
    )
    _add_agent(ex, required=True)
    ex.add_argument("--format", required=True, choices=("onnx", "c", "json"), help="what to write")
    ex.add_argument(
        "--out",
        help="file to write (default: policy.onnx, policy.c or policy.json; several agents: "
        "policy-NAME.EXT)",
    )
    ex.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    ex.add_argument(
        "--shield",
        action="store_true",
        help="export the shield the agent's config deploys beside the policy (C: lqrl_shield and "
        "lqrl_controller_step; JSON: its constants; not in ONNX)",
    )
    ex.set_defaults(func=_per_agent(_cmd_export, _export_name))
    return parser


def _export_name(args: argparse.Namespace, name: str) -> str:
    """The file of one of several agents `export` writes: --out (default policy.EXT) with
    -NAME after its stem."""
    from lqrl.export import FORMATS

    out = Path(args.out if args.out is not None else f"policy{FORMATS[args.format]}")
    return str(out.with_stem(f"{out.stem}-{name}"))


def _add_execution(parser: argparse.ArgumentParser, backend: bool = True) -> None:
    parser.add_argument(
        "--noise",
        type=_noise,
        metavar="SPEC",
        help=NOISE_HELP + " (default: execution.noise, exact)",
    )
    parser.add_argument(
        "--shots", type=_shots, metavar="N", help=SHOTS_HELP + " (default: execution.shots, exact)"
    )
    if backend:
        parser.add_argument(
            "--backend",
            choices=("lqrl", "aer"),
            help=BACKEND_HELP + " (default: execution.backend, lqrl)",
        )


def main(argv: Sequence[str] | None = None) -> int:
    """Run the `lqrl` command; returns the process exit code (see the module docstring)."""
    args = build_parser().parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    prefix = f"lqrl {args.command}"
    with _sigterm() as terminated:
        try:
            from lqrl.threads import threads

            with threads(args.threads):
                code = func(args)
        except KeyboardInterrupt:
            how = "terminated" if terminated.is_set() else "interrupted"
            print(f"{prefix}: {how}; earlier results are as they were", file=sys.stderr)
            code = 130
        except Exception as err:
            message = user_message(err)
            if message is None:
                raise
            return _refuse(prefix, message)
        if code == 0:
            for note in getattr(args, "deprecated", []):
                print(note, file=sys.stderr)
        # A command that handled the interrupt itself (training keeps its checkpoint) returns
        # 130 too.
        return 143 if code == 130 and terminated.is_set() else code


@contextlib.contextmanager
def _sigterm() -> Iterator[threading.Event]:
    """SIGTERM as Ctrl-C while the command runs (`lqrl.errors.Terminated`, the interrupt
    paths), noted in the event yielded; the handler before is put back after."""
    noted = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield noted
        return

    def handler(signum: int, frame: object) -> None:
        noted.set()
        raise_terminated(signum, frame)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield noted
    finally:
        signal.signal(signal.SIGTERM, previous)


def _refuse(prefix: str, message: str) -> int:
    print(f"{prefix}: error: {shorten(message, MAX_MESSAGE)}", file=sys.stderr)
    return 2
