"""One CLI vocabulary: did-you-mean, `lqrl config keys/show`, defaults in every help, the old
spellings as deprecated aliases, population folders as --agent in every command, the thread
rule, and `gymnasium.make("lqrl/ACC-v0")` in a fresh interpreter."""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lqrl.cli import build_parser, main
from lqrl.config import Config
from lqrl.config.keys import config_keys, known_key

pytestmark = pytest.mark.usefixtures("one_thread")

IDEAL = Path(__file__).resolve().parents[1] / "configs" / "ideal.json"


def _refused(argv, capsys):
    with pytest.raises(SystemExit) as stop:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert stop.value.code == 2 and len(err.splitlines()) == 1, err
    return err


def test_did_you_mean_for_subcommands_flags_and_set(capsys):
    assert "did you mean 'simulate'?" in _refused(["simulat"], capsys)
    assert "--agnet -> --agent" in _refused(["verify", "--agnet", "x"], capsys)
    assert "--scenaro -> --scenario" in _refused(["compare", "--scenaro", "paper"], capsys)
    assert "did you mean --set train.lr=0.1?" in _refused(
        ["controllers", "--set", "train.lr", "0.1"], capsys
    )
    assert main(["controllers", "--set", "train.lrr=0.1"]) == 2
    err = capsys.readouterr().err
    assert "unknown key; did you mean train.lr" in err and err.count("\n") == 1


def _leaves(data, prefix=""):
    for key, value in data.items():
        if isinstance(value, dict):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}"


def test_config_keys_cover_the_schema_with_types_defaults_and_docs(capsys):
    keys = config_keys()
    assert all(k.doc and k.type for k in keys), [k.path for k in keys if not k.doc]
    # Every field of the default config is a key, and every default printed is that field's.
    default = Config().model_dump(mode="json")
    for leaf in _leaves(default):
        assert known_key(leaf), leaf
    by_path = {k.path: k for k in keys}
    assert json.loads(by_path["train.lr"].default) == default["train"]["lr"]
    assert by_path["plant.h"].type == "float" and by_path["train.grad"].type.count("|") == 2
    assert not known_key("train.lrr") and known_key("train.mixture.paper")
    assert main(["config", "keys", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["key"] for r in rows] == [k.path for k in keys]
    assert main(["config", "keys", "train.region"]) == 0
    lines = capsys.readouterr().out.splitlines()
    from lqrl.config.schema import RegionConfig

    # The section's own line, then one per field.
    assert lines[0].startswith("train.region ") and len(lines) == 1 + len(RegionConfig.model_fields)


def test_config_show_is_the_resolved_config(capsys):
    assert main(["config", "show", "--set", "plant.h=1.5", "--set", "train.lr=0.3"]) == 0
    shown = json.loads(capsys.readouterr().out)
    expected = Config().model_dump(mode="json")
    expected["plant"]["h"], expected["train"]["lr"] = 1.5, 0.3
    assert shown == expected


def _subparsers():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices


def test_every_option_shows_its_default_and_every_help_has_examples():
    for name, parser in _subparsers().items():
        text = parser.format_help()
        assert "examples:\n  lqrl " + name in text, name
        for action in parser._actions:
            if not action.option_strings or action.help == argparse.SUPPRESS:
                continue
            # Flags, --help, required and repeatable options (--set, --agent) have no default.
            if action.nargs == 0 or action.required or isinstance(action, argparse._AppendAction):
                continue
            if any(
                g.required and action in g._group_actions for g in parser._mutually_exclusive_groups
            ):
                continue
            helped = parser._get_formatter()._get_help_string(action)
            assert "default" in helped, f"{name} {action.option_strings[0]}: {helped}"


def test_same_flag_same_spelling_everywhere():
    for name, parser in _subparsers().items():
        flags = {
            o for a in parser._actions if a.help != argparse.SUPPRESS for o in a.option_strings
        }
        assert "--agents" not in flags and "--scenarios" not in flags, name
        if "--agent" in flags:
            action = next(a for a in parser._actions if "--agent" in a.option_strings)
            assert action.dest == "agent" and isinstance(action, argparse._AppendAction), name
        assert "--threads" in flags, name
        if name not in ("demo", "train"):
            assert "--episodes" not in flags, name  # training episodes, only where one trains


def test_threads_follow_the_rule(monkeypatch, capsys):
    from lqrl.threads import resolve_threads

    seen = []
    monkeypatch.setattr("lqrl.cli._cmd_config", lambda args: seen.append(torch.get_num_threads()))
    before = torch.get_num_threads()
    main(["config", "keys", "--threads", "2"])
    monkeypatch.setenv("LQRL_THREADS", "3")
    main(["config", "keys"])
    assert seen == [2, 3] and torch.get_num_threads() == before
    monkeypatch.setenv("LQRL_THREADS", "many")
    with pytest.raises(Exception, match="LQRL_THREADS='many'"):
        resolve_threads()
    monkeypatch.delenv("LQRL_THREADS")
    assert resolve_threads() == 1


FRESH = """
import gymnasium as gym
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

env = gym.make("lqrl/ACC-v0", scenario="hard-brake", shield=True)
check_env(env.unwrapped)
sb3_check_env(gym.make("lqrl/ACC-v0", training=True))
plant = env.unwrapped.plant
print(plant.shield is not None, env.unwrapped.episodes.scenario.name)
cfg = {"plant": {"h": 1.5}}
print(gym.make("lqrl/ACC-v0", config=cfg).unwrapped.plant.dynamics.h)
"""


def test_gym_make_in_a_fresh_interpreter():
    done = subprocess.run(
        [sys.executable, "-c", FRESH], capture_output=True, text=True, timeout=300, check=False
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["True", "hard-brake", "1.5"]


@pytest.fixture(scope="module")
def population(tmp_path_factory):
    out = tmp_path_factory.mktemp("pop") / "seeds"
    # The ideal plant, where verify's certificate exists.
    short = ["--config", str(IDEAL), "--episodes", "1", "--set", "train.batch=2"]
    short += ["--set", "train.duration=0.5"]
    assert main(["train", "--seeds", "0:2", "--workers", "1", *short, "--out", str(out)]) == 0
    return out


def test_population_folder_as_agent_in_every_command(population, tmp_path, capsys):
    pop = str(population)
    sim = tmp_path / "sim"
    flags = ["--duration", "1", "--no-video"]
    assert main(["simulate", "--agent", pop, *flags, "--out", str(sim)]) == 0
    assert all((sim / f"seed-{k}" / "simulation_log.csv").is_file() for k in (0, 1))
    capsys.readouterr()
    small = ["--box", "z=-2:2,v_r=-1:1,v_e=18:22", "--depth", "8", "--a-l-max", "0"]
    assert main(["verify", "--agent", pop, *small, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert [r["controller"].rsplit("(", 1)[-1] for r in rows[:2]] == ["seed-0)", "seed-1)"]
    grid = ["--v-e", "20", "--out", str(tmp_path / "map")]
    assert main(["policy-map", "--agent", pop, *grid]) == 0
    assert (tmp_path / "map" / "seed-1" / "policy_map.csv").is_file()
    rob = ["--mismatch", "tau=0:0.2", "--points", "2", "--shot-seeds", "1", "--duration", "1"]
    rob += ["--scenario", "paper", "--out", str(tmp_path / "rob")]
    assert main(["robustness", "--agent", pop, *rob]) == 0
    assert (tmp_path / "rob" / "seed-0" / "robustness.csv").is_file()
    capsys.readouterr()
    assert main(["margins", "--agent", pop, "--no-verify", "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["rows"]) == 3  # two members and the LQR
    out = tmp_path / "policy.json"
    assert main(["export", "--agent", pop, "--format", "json", "--out", str(out)]) == 0
    assert (tmp_path / "policy-seed-0.json").is_file() and (
        tmp_path / "policy-seed-1.json"
    ).is_file()


def test_folders_that_hold_no_agent_are_one_line(population, tmp_path, capsys):
    demo = tmp_path / "demo"
    (demo / "paper").mkdir(parents=True)
    (demo / "paper" / "agent.pt").write_bytes((population / "seed-0" / "agent.pt").read_bytes())
    cases = [
        (str(tmp_path / "nope"), "no such run folder or agent.pt"),
        (str(population / "seed-0" / "agent.npy"), "theta alone"),
        (str(demo), f"its agents: {demo / 'paper'}"),
        (str(tmp_path), "holds no agent itself"),
    ]
    for agent, text in cases:
        for command in (["simulate", "--no-video"], ["verify"], ["compare"]):
            assert main([*command, "--agent", agent, "--out", str(tmp_path / "o")]) == 2
            err = capsys.readouterr().err
            assert text in err and err.count("\n") == 1, (command, err)
            assert f"--agent {agent}" in err


def test_old_spellings_still_work_with_a_note(population, tmp_path, capsys):
    argv = ["compare", "--agents", str(population / "seed-0"), "--scenarios", "paper"]
    argv += ["--shield", "off", "--duration", "1", "--episodes", "1", "--out", str(tmp_path / "c")]
    assert main(argv) == 0
    err = capsys.readouterr().err
    for old in ("--agents", "--scenarios", "--episodes"):
        assert f"{old} is deprecated" in err
