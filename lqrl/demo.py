"""`lqrl demo`: the main job (`make demo`), start to finish, into one folder (runs/demo by default).

1. The policy circuit's gradient by each diff method, side by side (cheap, complex128).
2. Train three agents: the paper's configuration (configs/paper.json, Table III: finite
   differences, plain gradient steps, the paper's V), the embedded default (autograd, Adam,
   the certified V) and the same default with the classical MLP policy.
3. Simulate both quantum agents on the paper scenario: log, Fig. 4 plots, video, metrics.
4. Table II: the classical controllers and the three agents on the paper scenario, without
   and with the shield, printed and written as comparison.md/.csv/.png.

Outputs: `<out>/{paper,default,mlp}/` (agent.pt, agent.npy, training_log.csv, config.json),
`<out>/sim-{paper,default}/` (`lqrl.sim.run.FILES`) and `<out>/comparison.*`. The folder is a
run folder of kind demo (`lqrl.files.open_run`): a rerun replaces it only with `--overwrite`, and
only once the new demo is complete.
"""

from __future__ import annotations

import sys
import textwrap
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from lqrl.config import Config, load_config, update_config
from lqrl.errors import InputError
from lqrl.files import open_run
from lqrl.quantum import DIFF_METHODS, VQC

__all__ = [
    "DEMO_COLUMNS",
    "PAPER_CONFIG",
    "circuit_report",
    "demo_configs",
    "demo_table",
    "run_demo",
]

DEMO_COLUMNS = (
    "controller",
    "rmse_z",
    "mean_abs_u",
    "min_gap",
    "collisions",
    "return",
    "decrease_certified",
    "shield_share",
)
"""The columns the demo prints (comparison.md holds all of `lqrl.compare.COLUMNS`)."""

WIDTH = 120
"""The widest line the demo prints; a wider table is printed one row per block."""

PAPER_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "paper.json"
"""The paper's configuration (Table III) in a clone of the repository."""


def circuit_report(seed: int = 0, batch: int = 64) -> str:
    """The policy circuit's gradient by each diff method, side by side, in complex128."""
    generator = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, 3, generator=generator, dtype=torch.float64)
    lines = [
        "Policy circuit: 3 qubits, R_y(pi tanh x) encoding, 2 layers of R_x R_y R_z + CNOT ring, "
        "<Z_0>",
        f"Gradient of sum <Z_0> over {batch} inputs, to weights and inputs (complex128):",
        f"  {'method':<16} {'max |diff| vs autograd':>23} {'wall ms':>9}",
    ]
    reference = None
    for method in DIFF_METHODS:
        model = VQC(
            diff_method=method,
            dtype=torch.complex128,
            generator=torch.Generator().manual_seed(seed),
        )
        model(x).sum()  # warm-up, so the wall time is the steady-state cost
        xx = x.clone().requires_grad_()
        start = time.perf_counter()
        model(xx).sum().backward()
        wall = (time.perf_counter() - start) * 1e3
        grad = torch.cat((model.weights.grad.reshape(-1), xx.grad.reshape(-1)))
        reference = grad if reference is None else reference
        lines.append(f"  {method:<16} {(grad - reference).abs().max().item():>23.2e} {wall:>9.2f}")
    return "\n".join(lines)


def demo_configs(
    seed: int = 0,
    episodes: int | None = None,
    duration: float | None = None,
    base: Config | None = None,
) -> dict[str, tuple[str, Config]]:
    """The three training runs by folder name: (description, resolved config).

    `episodes` replaces every run's training episodes; `duration` [s] every episode's length
    (training, simulation and comparison), both for a quick run; `base` replaces the embedded
    default of the default and MLP runs (`lqrl demo --config`).
    """
    if not PAPER_CONFIG.is_file():
        raise InputError(
            f"{PAPER_CONFIG}: not found; the demo trains the paper's configuration from a clone "
            "of the repository (make demo)"
        )
    default = Config() if base is None else base
    where = (
        "embedded default" if base is None or base == Config() else "config given (--config, --set)"
    )
    runs = {
        "paper": ("the paper's configuration (configs/paper.json)", load_config(PAPER_CONFIG)),
        "default": (f"the {where}", default),
        "mlp": (f"the classical MLP policy ({where})", default),
    }
    resolved = {}
    for name, (text, cfg) in runs.items():
        changes: dict[str, Any] = {"train": {"seed": seed}}
        if episodes is not None:
            changes["train"]["episodes"] = episodes
        if duration is not None:
            changes["plant"] = {"duration": duration}
            if cfg.train.duration is not None:
                changes["train"]["duration"] = min(duration, cfg.train.duration)
        if name == "mlp":
            changes["policy"] = {"kind": "mlp"}
        cfg = update_config(cfg, changes)
        method = f"{cfg.train.grad}, {cfg.train.optimizer}, {cfg.lyapunov.candidate} V"
        # The bar counts updates, each from a batch of rollouts (the config's "episodes").
        steps = f"{cfg.train.episodes} update(s) of {cfg.train.batch} episodes"
        resolved[name] = (f"{text}: {steps}, {method}", cfg)
    return resolved


def demo_table(rows: Sequence[Mapping[str, Any]], width: int = WIDTH) -> str:
    """The comparison's `DEMO_COLUMNS` as a Markdown table, or, where a line of it would be
    wider than `width` characters, as one block per row: the controller, then its figures as
    "title value" pairs, as many to a line as fit (a pair is never split)."""
    from lqrl.results import markdown

    table = markdown(rows, DEMO_COLUMNS)
    if max(map(len, table.splitlines())) <= width:
        return table
    table_lines = table.splitlines()
    heads = [h.strip() for h in table_lines[0].strip("|").split("|")]
    blocks = []
    for line in table_lines[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        pairs = [f"{h} {c}" for h, c in zip(heads[1:], cells[1:], strict=True)]
        blocks += [textwrap.fill(cells[0], width), *_packed(pairs, width, "  ")]
    return "\n".join(blocks)


def _packed(items: Sequence[str], width: int, indent: str) -> list[str]:
    """`items` joined by ", " into lines of at most `width` characters after `indent`, an item
    never split across lines (one longer than a line stands alone)."""
    lines: list[str] = []
    current = ""
    for item in items:
        joined = f"{current}, {item}" if current else item
        if current and len(indent) + len(joined) + 1 > width:
            lines.append(f"{indent}{current},")
            current = item
        else:
            current = joined
    return [*lines, f"{indent}{current}"]


def run_demo(
    seed: int = 0,
    out: str | Path = "runs/demo",
    *,
    episodes: int | None = None,
    duration: float | None = None,
    video: bool = True,
    overwrite: bool = False,
    config: str | Path | None = None,
    overrides: Sequence[str] = (),
) -> None:
    """Run the demo (module docstring) into the run folder `out`, printing each stage and the
    final table. Everything is made in a staging folder inside `out` and replaces an earlier
    demo there (`overwrite`) only once all of it is complete: Ctrl-C (or a failure) at any stage
    stops the whole demo and leaves `out` as it was. `config` (a JSON file) and `overrides`
    (`--set` items) make the config of the default and MLP runs and of the comparison's
    classical rows, in place of the embedded default."""
    from lqrl.agents import load_agent
    from lqrl.compare import (
        classical_contenders,
        compare,
        load_contenders,
        write_comparison,
    )
    from lqrl.experiment import Experiment
    from lqrl.sim.run import simulate
    from lqrl.train import StopReason, train

    began = time.perf_counter()
    out = Path(out)
    base = load_config(config, overrides)
    runs = demo_configs(seed, episodes, duration, base)
    stages = len(runs) + 3  # the runs, two simulations, the comparison
    with open_run(out, "demo", overwrite=overwrite) as run, run.staged() as stage:
        print(circuit_report(seed))
        for i, (name, (text, cfg)) in enumerate(runs.items(), 1):
            print(f"\n[{i}/{stages}] training {text} -> {out / name}", flush=True)
            result = train(cfg, stage.path / name)
            if result.stop is StopReason.INTERRUPTED:
                raise KeyboardInterrupt
            last = result.log.iloc[-1]
            summary = f"final J {last['J']:.6g}, {last['wall_s']:.1f} s"
            print(f"  {summary}" + (f" ({result.note})" if result.note else ""), flush=True)
        for i, name in enumerate(("paper", "default"), len(runs) + 1):
            print(
                f"\n[{i}/{stages}] simulating the {name} agent on the paper scenario",
                flush=True,
            )
            policy, cfg = load_agent(stage.path / name)
            sim_cfg = update_config(cfg, {"scenario": {"name": "paper"}})
            sim = simulate(
                policy,
                Experiment(sim_cfg),
                stage.path / f"sim-{name}",
                video=video,
                progress=sys.stderr.isatty(),
                dtype=policy.dtype,
            )
            shown = ", ".join(path.name for path in sim.paths.values())
            rmse = sim.metrics["rmse_z"]
            print(f"  RMSE_z {rmse:.4g} m; wrote {out / f'sim-{name}'}: {shown}")
        print(f"\n[{stages}/{stages}] comparing on the paper scenario (Table II)", flush=True)
        # base: the plant, reward and the classical rows' (certified) candidate
        contenders = [
            *classical_contenders(Experiment(base)),
            *load_contenders(stage.path / n for n in runs),
        ]
        rows = compare(contenders, ["paper"], base, duration=duration)
        names = [p.name for p in write_comparison(rows, stage.path).values()]
    print(demo_table(rows))
    print(f"wrote {', '.join(str(out / name) for name in names)}")
    print(f"demo took {time.perf_counter() - began:.0f} s")
