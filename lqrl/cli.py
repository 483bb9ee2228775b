"""The `lqrl` command line: one subcommand per job, each a thin layer over the Python API.

Bad input anywhere (arguments, config, CSV, checkpoints) ends in one line on stderr and exit
code 2, with nothing half-written.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from lqrl import __version__
from lqrl.errors import InputError


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (not usage text plus a line), exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _cmd_demo(args: argparse.Namespace) -> int:
    from lqrl.demo import run_demo

    run_demo(seed=args.seed)
    return 0


def _cmd_qasm(args: argparse.Namespace) -> int:
    import torch

    from lqrl.quantum import VQC

    if len(args.x) != args.qubits:
        raise InputError(f"--x: expected {args.qubits} values (one per qubit), got {len(args.x)}")
    generator = torch.Generator().manual_seed(args.seed)
    circuit = VQC(n_qubits=args.qubits, n_layers=args.layers, generator=generator)
    sys.stdout.write(circuit.to_qasm(torch.tensor(args.x), measure=args.measure))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="lqrl", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"lqrl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    demo = sub.add_parser("demo", help="the README's main job on the embedded defaults")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(func=_cmd_demo)

    qasm = sub.add_parser("qasm", help="OpenQASM 2.0 of the policy circuit bound to one input")
    qasm.add_argument("--x", type=float, nargs="+", required=True, help="inputs, one per qubit")
    qasm.add_argument("--qubits", type=int, default=3)
    qasm.add_argument("--layers", type=int, default=2)
    qasm.add_argument("--seed", type=int, default=0, help="seed of the random weights")
    qasm.add_argument("--measure", action="store_true", help="append a readout measurement")
    qasm.set_defaults(func=_cmd_qasm)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the `lqrl` command; returns the process exit code."""
    args = build_parser().parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except InputError as err:
        print(f"lqrl {args.command}: error: {err}", file=sys.stderr)
        return 2
