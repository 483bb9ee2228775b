"""Hostile inputs and faults, third round: nothing a file names is imported, nothing lqrl did
not make is deleted, nothing a file or argument asks for is unbounded.

Each test forges the file or runs the command that showed a defect and pins the one-line
refusal (exit 2), the signal's exit code, or the correct result, with every path the command
did not create left as it was.
"""

import hashlib
import io
import json
import sys
import zipfile
from pathlib import Path

import pytest
import torch

import lqrl.limits
from lqrl.cli import MAX_MESSAGE, main
from lqrl.config import Config, apply_overrides
from lqrl.train import train
from tests.helpers import IDEAL_PATH, write_baseline

pytestmark = pytest.mark.usefixtures("one_thread")

TINY = ["train.duration=0.5", "train.batch=2", "plant.duration=2.0"]
SET = [arg for item in TINY for arg in ("--set", item)]
"""TINY as the command line's --set arguments."""


def _refused(argv: list[str], capsys, *expected: str) -> str:
    """Run the command; it must exit 2 with one bounded line naming `expected`."""
    try:
        code = main(argv)
    except SystemExit as stop:
        code = stop.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert len(err) <= MAX_MESSAGE + 40, len(err)
    for text in expected:
        assert text in err, err
    return err


def _snapshot(folder: Path) -> dict[str, str]:
    """Every path below `folder` by relative path, with its content's hash (folders: "dir")."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        if p.is_file()
        else "dir"
        for p in sorted(folder.rglob("*"))
    }


@pytest.fixture(scope="module")
def baseline(tmp_path_factory) -> Path:
    """An untrained SAC baseline's run folder, to forge copies of."""
    folder = tmp_path_factory.mktemp("baseline") / "sac"
    write_baseline(folder)
    return folder


@pytest.fixture(scope="module")
def agent(tmp_path_factory) -> Path:
    """A tiny trained quantum agent (2 episodes)."""
    out = tmp_path_factory.mktemp("agent") / "run"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(apply_overrides(Config(), ["train.episodes=2", *TINY]), out, progress=False)
    finally:
        torch.set_num_threads(threads)
    return out


def _forge(source: Path, target: Path, members: dict, compress: int = zipfile.ZIP_STORED) -> None:
    """A copy of the run folder `source` at `target` whose model.zip has `members` replaced
    (name -> bytes, or a function of the original bytes)."""
    target.mkdir()
    for item in source.iterdir():
        if item.name != "model.zip":
            (target / item.name).write_bytes(item.read_bytes())
    with (
        zipfile.ZipFile(source / "model.zip") as src,
        zipfile.ZipFile(target / "model.zip", "w", compression=compress) as dst,
    ):
        for info in src.infolist():
            payload = src.read(info)
            change = members.get(info.filename)
            if change is not None:
                payload = change(payload) if callable(change) else change
            dst.writestr(info.filename, payload)


def _with_data(**fields):
    def change(payload: bytes) -> bytes:
        return json.dumps({**json.loads(payload), **fields}).encode()

    return change


# Security -------------------------------------------------------------------------------


@pytest.mark.parametrize("env", ["lqrl_hostile_hook:X-v0", "lqrl_hostile_pkg.hook:X-v0"])
def test_a_model_zip_naming_an_env_module_imports_nothing(
    env, baseline, tmp_path, monkeypatch, capsys
):
    """S1: SB3 hands data["env"] to gym.make, which imports the module it names."""
    marker = tmp_path / "MARKER"
    mods = tmp_path / "mods"
    (mods / "lqrl_hostile_pkg").mkdir(parents=True)
    code = f"open({str(marker)!r}, 'w').write('ran')\n"
    (mods / "lqrl_hostile_hook.py").write_text(code)
    (mods / "lqrl_hostile_pkg" / "__init__.py").write_text("")
    (mods / "lqrl_hostile_pkg" / "hook.py").write_text(code)
    monkeypatch.syspath_prepend(str(mods))
    forged = tmp_path / "forged"
    _forge(baseline, forged, {"data": _with_data(env=env)})
    out = tmp_path / "out"
    for argv in (
        ["simulate", "--agent", str(forged), "--no-video", "--duration", "1", "--out", str(out)],
        ["compare", "--agent", str(forged), "--scenario", "paper", "--out", str(out)],
        ["verify", "--agent", str(forged)],
    ):
        _refused(argv, capsys, "names an environment")
    assert not marker.exists() and not out.exists()
    assert "lqrl_hostile_hook" not in sys.modules and "lqrl_hostile_pkg" not in sys.modules


def test_a_model_zip_whose_data_inflates_past_its_bound_is_refused_uninflated(
    baseline, tmp_path, capsys
):
    """S2: a data member of a few kB compressed that inflates to megabytes (1 GiB in the
    report) is refused from the archive's directory."""
    forged = tmp_path / "forged"
    bomb = _with_data()  # the same data, padded with whitespace that deflates to nothing
    _forge(
        baseline,
        forged,
        {"data": lambda p: bomb(p) + b" " * (8 * 2**20)},
        compress=zipfile.ZIP_DEFLATED,
    )
    assert (forged / "model.zip").stat().st_size < 100_000
    argv = ["simulate", "--agent", str(forged), "--no-video", "--out", str(tmp_path / "o")]
    _refused(argv, capsys, "the member data inflates to 8,", "more than the 1,048,576")


def test_a_model_zip_of_many_members_or_a_huge_policy_is_refused(baseline, tmp_path, capsys):
    many = tmp_path / "many"
    _forge(baseline, many, {})
    with zipfile.ZipFile(many / "model.zip", "a") as archive:
        for k in range(100):
            archive.writestr(f"junk{k}", b"")
    argv = ["simulate", "--agent", str(many), "--no-video", "--out", str(tmp_path / "o")]
    _refused(argv, capsys, "members, more than the 64")
    huge = tmp_path / "huge"
    limit = lqrl.limits.ZIP_MEMBERS["model.zip"][1]
    _forge(
        baseline,
        huge,
        {"policy.pth": lambda p: p + b"\0" * (limit + 1)},
        compress=zipfile.ZIP_DEFLATED,
    )
    argv = ["simulate", "--agent", str(huge), "--no-video", "--out", str(tmp_path / "o")]
    _refused(argv, capsys, "the member policy.pth inflates to", f"more than the {limit:,}")


def _deflated_checkpoint(agent: Path, path: Path, extra: int) -> None:
    """agent.pt with a zero tensor of `extra` float64 values in its optimiser state, re-zipped
    with deflate (the zeros compress to almost nothing)."""
    raw = torch.load(agent / "agent.pt", weights_only=True)
    raw["optimizer"]["state"][0]["padding"] = torch.zeros(extra, dtype=torch.float64)
    buffer = io.BytesIO()
    torch.save(raw, buffer)
    with (
        zipfile.ZipFile(buffer) as src,
        zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as dst,
    ):
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))


def test_a_deflated_checkpoint_inflating_past_its_bound_is_refused(
    agent, tmp_path, monkeypatch, capsys
):
    """S3: agent.pt re-zipped with deflate, a huge zero tensor in its optimiser state (2 GiB
    from 9 MB in the report; here 8 MB from a few kB against a bound lowered to 4 MiB, the
    mechanism the real bound of 512 MiB uses)."""
    forged = tmp_path / "forged"
    forged.mkdir()
    for name in ("config.json", "agent.npy", "training_log.csv", "lqrl-run.json"):
        (forged / name).write_bytes((agent / name).read_bytes())
    _deflated_checkpoint(agent, forged / "agent.pt", 2**20)
    assert (forged / "agent.pt").stat().st_size < 200_000
    monkeypatch.setitem(lqrl.limits.ZIP_MEMBERS, "agent.pt", (4096, 4 * 2**20, 4 * 2**20))
    out = tmp_path / "out"
    for argv in (
        ["simulate", "--agent", str(forged), "--no-video", "--duration", "1", "--out", str(out)],
        ["train", "--out", str(forged), "--resume", "--episodes", "3"],
    ):
        _refused(argv, capsys, "the member", "inflates to 8,388,", "more than the 4,194,304")
    assert lqrl.limits.FILE_BYTES["agent.pt"] <= 2**29


# Data loss ------------------------------------------------------------------------------


def _meanwhile(new: Path):
    """What another command and a user write into `new` while an lqrl command runs there;
    then the command is interrupted."""

    def interrupted(*args, **kwargs):
        assert main(["simulate", "--controller", "zero", "--duration", "1", "--no-video",
                     "--out", str(new / "other-run")]) == 0  # fmt: skip
        (new / "notes.txt").write_text("mine")
        raise KeyboardInterrupt

    return interrupted


@pytest.mark.parametrize("command", ["compare", "demo"])
def test_ctrl_c_removes_only_what_the_command_made(command, tmp_path, monkeypatch, capsys):
    """D1: Ctrl-C in `compare --out NEW/cmp` (or demo) deleted all of NEW, the outermost folder
    it had created, with another run and a user's file written there meanwhile."""
    import lqrl.compare
    import lqrl.demo

    new = tmp_path / "NEW"
    if command == "compare":
        monkeypatch.setattr(lqrl.compare, "compare", _meanwhile(new))
        argv = ["compare", "--scenario", "paper", "--out", str(new / "cmp")]
    else:
        monkeypatch.setattr(lqrl.demo, "circuit_report", _meanwhile(new))
        argv = ["demo", "--episodes", "1", "--no-video", "--out", str(new / "cmp")]
    assert main(argv) == 130
    assert "interrupted" in capsys.readouterr().err
    assert (new / "notes.txt").read_text() == "mine"
    assert (new / "other-run" / "simulation_log.csv").is_file()
    assert sorted(p.name for p in new.iterdir()) == ["notes.txt", "other-run"]


def test_a_refused_folder_keeps_its_lqrl_named_entries(tmp_path, capsys):
    """D2: a folder of user files was refused only after the sweep of `.lqrl-*` leftovers had
    deleted such entries of the user's."""
    folder = tmp_path / "mine"
    (folder / ".lqrl-cache").mkdir(parents=True)
    (folder / ".lqrl-cache" / "a").write_text("a")
    (folder / ".lqrl-0123456789ab.tmp").write_text("b")
    (folder / "thesis.tex").write_text("c")
    before = _snapshot(folder)
    argv = ["simulate", "--controller", "zero", "--no-video", "--overwrite", "--out", str(folder)]
    _refused(argv, capsys, "holds files lqrl did not write")
    assert _snapshot(folder) == before
    (folder / "thesis.tex").unlink()  # only lqrl-like names: still not lqrl's
    before = _snapshot(folder)
    _refused(argv, capsys, "holds files lqrl did not write")
    assert _snapshot(folder) == before


def test_a_forged_manifest_deletes_nothing(agent, tmp_path, capsys):
    """D3: a manifest whose entries named thesis.tex and data made `train --overwrite` delete
    them."""
    run = tmp_path / "run"
    run.mkdir()
    for item in agent.iterdir():
        (run / item.name).write_bytes(item.read_bytes())
    (run / "thesis.tex").write_text("chapter 1")
    (run / "data").mkdir()
    (run / "data" / "measurements.csv").write_text("1,2\n")
    manifest = json.loads((run / "lqrl-run.json").read_text())
    manifest["entries"] += ["data", "thesis.tex"]
    (run / "lqrl-run.json").write_text(json.dumps(manifest))
    before = _snapshot(run)
    argv = ["train", "--episodes", "1", *SET]
    _refused([*argv, "--overwrite", "--out", str(run)], capsys, "'data', 'thesis.tex'", "never")
    _refused([*argv, "--resume", "--out", str(run)], capsys, "'data', 'thesis.tex'")
    assert _snapshot(run) == before


def test_a_members_folder_is_locked_with_its_population(tmp_path, capsys):
    """D4: `train --overwrite --out P/seed-0` ran while the population P trained, the last
    writer winning."""
    from lqrl.files import open_run

    population = tmp_path / "P"
    argv = ["train", "--episodes", "1", *SET]
    assert main([*argv, "--seeds", "0:2", "--workers", "1", "--out", str(population)]) == 0
    capsys.readouterr()
    before = _snapshot(population)
    with open_run(population, "population", resume=True):  # the population, training
        _refused(
            [*argv, "--overwrite", "--out", str(population / "seed-0")],
            capsys,
            "belongs to the run in",
            "another lqrl command is writing now",
        )
    with open_run(population / "seed-0", "train", resume=True):  # the member, training
        _refused(
            [*argv, "--seeds", "0:2", "--resume", "--episodes", "2", "--out", str(population)],
            capsys,
            "another lqrl command is writing this folder now",
        )
    assert _snapshot(population) == before


def test_analyze_plots_replace_a_file_only_when_asked(tmp_path, capsys):
    """D5: `analyze FILE.csv --plots` replaced a user's FILE_plots.png beside it."""
    sim = tmp_path / "sim"
    assert main(["simulate", "--controller", "lqr", "--duration", "1", "--no-video",
                 "--out", str(sim)]) == 0  # fmt: skip
    log = tmp_path / "FILE.csv"
    log.write_bytes((sim / "simulation_log.csv").read_bytes())
    mine = tmp_path / "FILE_plots.png"
    mine.write_bytes(b"my figure")
    capsys.readouterr()
    _refused(["analyze", str(log), "--plots"], capsys, "FILE_plots.png", "--overwrite")
    assert mine.read_bytes() == b"my figure"
    assert main(["analyze", str(log), "--plots", "--overwrite"]) == 0
    assert mine.read_bytes()[:4] == b"\x89PNG"


# Wrong results --------------------------------------------------------------------------


def _theta(folder: Path) -> torch.Tensor:
    return torch.load(folder / "agent.pt", weights_only=True)["theta"]


def _single(seed: int, episodes: int) -> torch.Tensor:
    cfg = apply_overrides(Config(), [*TINY, f"train.seed={seed}", f"train.episodes={episodes}"])
    return train(cfg, progress=False).policy.theta()


def test_a_member_resumed_alone_does_not_freeze_the_others(tmp_path, capsys):
    """W1: after one member was resumed on its own (a documented workflow), `--resume` of the
    population froze the others as "stopped on a non-finite J", exit 1."""
    population = tmp_path / "P"
    argv = ["train", *SET, "--workers", "1"]
    assert main([*argv, "--episodes", "2", "--seeds", "0:2", "--out", str(population)]) == 0
    member = ["train", "--episodes", "3", "--resume", "--out", str(population / "seed-0")]
    assert main(member) == 0
    resume = [*argv, "--episodes", "3", "--seeds", "0:2", "--resume", "--out", str(population)]
    assert main(resume) == 0, capsys.readouterr().err
    summary = json.loads(
        json.dumps(__import__("pandas").read_csv(population / "population.csv").to_dict("list"))
    )
    assert summary["episodes"] == [3, 3] and summary["stop"] == ["completed", "completed"]
    for seed in (0, 1):
        # A member is its single run to 1e-6 relative (the trainer's requirement): at this
        # batch of 2 the matrix kernel of 2 rows' states rounds the last bit apart from one's.
        theta, alone = _theta(population / f"seed-{seed}"), _single(seed, 3)
        assert (theta - alone).abs().max() <= 1e-6 * alone.abs().max()


def test_a_killed_worker_is_one_line_and_resume_catches_its_members_up(
    tmp_path, monkeypatch, capsys
):
    """C5: `kill -9` of one worker was a RuntimeError traceback; W1: with checkpoint-every > 1
    its members were then frozen behind the others on --resume."""
    import os
    import signal

    import lqrl.train.update as update_module

    marker, real, calls = tmp_path / "killed", update_module.row_gradients, []

    def dying(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:  # the third update of the first worker to get there
            try:
                os.close(os.open(marker, os.O_CREAT | os.O_EXCL))
            except FileExistsError:
                pass
            else:
                os.kill(os.getpid(), signal.SIGKILL)
        return real(*args, **kwargs)

    monkeypatch.setattr(update_module, "row_gradients", dying)
    population = tmp_path / "P"
    argv = ["train", *SET, "--episodes", "4", "--seeds", "0:2"]
    argv += ["--workers", "2", "--out", str(population)]
    _refused([*argv, "--checkpoint-every", "2"], capsys, "died (killed by SIGKILL)", "--resume")
    monkeypatch.setattr(update_module, "row_gradients", real)
    episodes = sorted(
        torch.load(population / f"seed-{s}" / "agent.pt", weights_only=True)["episode"]
        for s in (0, 1)
    )
    assert episodes[0] == 2 and episodes[1] >= 2  # the killed one at its last checkpoint
    assert main([*argv, "--resume"]) == 0, capsys.readouterr().err
    for seed in (0, 1):
        assert torch.equal(_theta(population / f"seed-{seed}"), _single(seed, 4))


def test_a_population_stopped_before_its_summary_gets_it_on_resume(tmp_path, capsys):
    """Interrupted after its last episode but before population.csv (a sweep's trial
    cancelled there, found by the sweep tests): --resume trained nothing and wrote nothing,
    and the sweep then failed on the missing summary."""
    population = tmp_path / "P"
    argv = ["train", *SET, "--episodes", "1", "--seeds", "0:2", "--workers", "1"]
    assert main([*argv, "--out", str(population)]) == 0
    written = (population / "population.csv").read_text()
    (population / "population.csv").unlink()
    (population / "population.md").unlink()
    capsys.readouterr()
    assert main([*argv, "--resume", "--out", str(population)]) == 0
    assert "wrote its summary" in capsys.readouterr().err
    assert (population / "population.csv").read_text() == written
    assert (population / "population.md").is_file()


@pytest.mark.parametrize(
    "text",
    [
        '{"plant": {"dt": 0.05, "dt": 0.1}}',
        '{"plant": {"dt": 0.05}, "plant": {"h": 2.0}}',
    ],
)
def test_a_config_repeating_a_key_is_refused(text, tmp_path, capsys):
    """W3: repeated keys in configs and their sections were accepted, the last winning."""
    path = tmp_path / "cfg.json"
    path.write_text(text)
    _refused(["controllers", "--config", str(path)], capsys, "is given twice", "cfg.json")


def test_a_set_value_repeating_a_key_or_nested_too_deep_is_refused(capsys):
    """W3 and C1: the same in `--set` JSON values (and 100,000 brackets: RecursionError)."""
    value = '{"dt": 0.05, "dt": 0.1}'
    _refused(["controllers", "--set", f"plant={value}"], capsys, '"dt" is given twice')
    deep = "[" * 100_000 + "]" * 100_000
    _refused(["controllers", "--set", f"plant.dt={deep}"], capsys, "--set plant.dt: JSON nested")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        # W4: one value broadcast over three observations (RMSE 47.65 m instead of 59.25 m).
        ({"mean": [0.0], "var": [1.0]}, "mean: List should have at least 3 items"),
        ({"enabled": "false"}, "enabled: Input should be a valid boolean"),
        # C6: tracebacks in simulate and verify.
        ({"mean": [0.0, 0.0, 0.0, 0.0]}, "mean: List should have at most 3 items"),
        ({"var": [1.0, -1.0, 1.0]}, "var.1: Input should be greater than or equal to 0"),
        ({"mean": [0.0, float("nan"), 0.0]}, "mean.1: Input should be a finite number"),
        ({"epsilon": -1e-8}, "epsilon: Input should be greater than or equal to 0"),
        ({"var": [0.0, 0.0, 0.0], "epsilon": 0.0}, "var + epsilon must be > 0"),
        ({"clip_obs": 0.0}, "clip_obs: Input should be greater than 0"),
        ({"scale": 2.0}, "scale: unknown field"),
    ],
)
def test_a_bad_obs_norm_is_one_line(change, message, baseline, tmp_path, capsys):
    forged = tmp_path / "forged"
    _forge(baseline, forged, {})
    norm = json.loads((forged / "obs_norm.json").read_text())
    (forged / "obs_norm.json").write_text(json.dumps({**norm, **change}))
    out = tmp_path / "out"
    for argv in (
        ["simulate", "--agent", str(forged), "--no-video", "--duration", "1", "--out", str(out)],
        ["verify", "--agent", str(forged)],
    ):
        _refused(argv, capsys, "obs_norm.json: ", message)


def test_nan_weights_in_a_model_zip_are_one_line(baseline, tmp_path, capsys):
    """C6: NaN weights in model.zip."""

    def poison(payload: bytes) -> bytes:
        state = torch.load(io.BytesIO(payload), weights_only=True)
        next(iter(state.values())).fill_(float("nan"))
        buffer = io.BytesIO()
        torch.save(state, buffer)
        return buffer.getvalue()

    forged = tmp_path / "forged"
    _forge(baseline, forged, {"policy.pth": poison})
    for argv in (
        ["simulate", "--agent", str(forged), "--no-video", "--out", str(tmp_path / "o")],
        ["verify", "--agent", str(forged)],
    ):
        _refused(argv, capsys, "policy.pth: ", "holds NaN, Inf or non-float weights")


def test_a_pickle_in_policy_pth_is_one_line_without_a_warning(baseline, tmp_path, capfd):
    """U5: a pickle in policy.pth printed torch's multi-line warning first."""
    import pickle

    forged = tmp_path / "forged"
    _forge(baseline, forged, {"policy.pth": pickle.dumps({"a": 1})})
    code = main(["simulate", "--agent", str(forged), "--no-video", "--out", str(tmp_path / "o")])
    err = capfd.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "policy.pth: not a readable" in err, err


# Hangs and unbounded resources ----------------------------------------------------------


@pytest.mark.parametrize("arch", [[20000, 20000], [8000, 8000], {"pi": [64], "qf": [9000, 9000]}])
def test_huge_networks_in_a_model_zip_are_refused_before_they_are_built(
    arch, baseline, tmp_path, capsys
):
    """H1: net_arch [20000, 20000] in a 110 KB model.zip ran past 300 s; [8000, 8000] took 70 s
    and 1.6 GB before a size mismatch."""
    forged = tmp_path / "forged"
    _forge(baseline, forged, {"data": _with_data(policy_kwargs={"net_arch": arch})})
    argv = ["simulate", "--agent", str(forged), "--no-video", "--out", str(tmp_path / "o")]
    _refused(argv, capsys, "policy_kwargs.net_arch", "more than the 4,194,304 a baseline")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"net_arch": [64, 64], "activation_fn": "x"}, "activation_fn: unknown field"),
        ({"net_arch": [64, 0]}, "net_arch"),
        ({"net_arch": [16, 16]}, "policy.pth does not fit policy_kwargs"),
    ],
)
def test_a_model_zip_policy_kwargs_is_validated(kwargs, message, baseline, tmp_path, capsys):
    forged = tmp_path / "forged"
    _forge(baseline, forged, {"data": _with_data(policy_kwargs=kwargs)})
    argv = ["simulate", "--agent", str(forged), "--no-video", "--out", str(tmp_path / "o")]
    _refused(argv, capsys, message)


def test_pipes_and_devices_are_refused_unread(agent, baseline, tmp_path, capsys):
    """H4: a FIFO or /dev/zero as model.zip, agent.pt, a scenario CSV or obs_norm.json blocked
    forever or read until memory ran out. Under an alarm, so that a regression fails instead of
    hanging the suite."""
    import os
    import signal

    cases = []
    for k, special in enumerate((os.mkfifo, lambda p: p.symlink_to("/dev/zero"))):
        run = tmp_path / f"run{k}"
        run.mkdir()
        for item in agent.iterdir():
            if item.name != "agent.pt":
                (run / item.name).write_bytes(item.read_bytes())
        special(run / "agent.pt")
        cases.append(["simulate", "--agent", str(run), "--no-video", "--out", str(tmp_path / "o")])
    for target in ("model.zip", "obs_norm.json", "baseline.json"):
        run = tmp_path / f"bl-{target.replace('.', '-')}"
        run.mkdir()
        for item in baseline.iterdir():
            if item.name != target:
                (run / item.name).write_bytes(item.read_bytes())
        (run / target).symlink_to("/dev/zero")
        cases.append(["simulate", "--agent", str(run), "--no-video", "--out", str(tmp_path / "o")])
    os.mkfifo(tmp_path / "lead.csv")
    cases.append(["controllers", "--scenario", str(tmp_path / "lead.csv")])
    cases.append(["controllers", "--config", "/dev/zero"])
    os.mkfifo(tmp_path / "spec.json")
    cases.append(["sweep", str(tmp_path / "spec.json"), "--out", str(tmp_path / "s")])

    def hung(signum, frame):
        raise AssertionError("a read of a pipe or device did not return")

    previous = signal.signal(signal.SIGALRM, hung)
    try:
        for argv in cases:
            signal.alarm(30)
            _refused(argv, capsys, "not a regular file")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert not (tmp_path / "o").exists() and not (tmp_path / "s").exists()


def test_a_robustness_run_past_its_bound_is_refused_before_the_agent_loads(tmp_path, capsys):
    """H5: `robustness --shots` took 2000 settings x 100 seeds (about 80 h)."""
    shots = ",".join(str(n) for n in range(1, 2001))
    agent = tmp_path / "agent.pt"
    agent.write_bytes(b"never read")
    argv = ["robustness", "--agent", str(agent), "--shots-sweep", shots, "--shot-seeds", "100"]
    _refused(argv, capsys, "2,000 settings x up to 100 seeds = 200,000", "more than the 1,000")


def test_a_population_past_memory_is_refused_before_its_members_are_built(
    tmp_path, monkeypatch, capsys
):
    """H6: `train --seeds 0:65536` built every member (32 s, 1.7 GB) before refusing."""
    from lqrl.experiment import Experiment

    def no_policy(*args, **kwargs):
        raise AssertionError("a member was built")

    monkeypatch.setattr(Experiment, "policy", no_policy)
    argv = ["train", "--seeds", "0:65536", "--out", str(tmp_path / "P")]
    _refused(argv, capsys, "a rollout of 2,097,152 episodes", "GiB")
    assert not (tmp_path / "P").exists()


# Tracebacks -----------------------------------------------------------------------------


@pytest.mark.parametrize("target", ["baseline.json", "config.json", "obs_norm.json", "data"])
def test_deeply_nested_baseline_files_are_one_line(target, baseline, tmp_path, capsys):
    """C1: 100,000 nested brackets in baseline.json, a baseline's config.json, obs_norm.json or
    model.zip's data: RecursionError."""
    deep = b"[" * 100_000 + b"]" * 100_000
    forged = tmp_path / "forged"
    _forge(baseline, forged, {"data": deep} if target == "data" else {})
    if target != "data":
        (forged / target).write_bytes(deep)
    argv = ["simulate", "--agent", str(forged), "--no-video", "--out", str(tmp_path / "o")]
    _refused(argv, capsys, "JSON nested too deeply")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        # C7: OverflowError. verify runs on the ideal plant, where the certificate exists.
        (
            ["verify", "--controller", "lqr", "--a-l-max", "1e155", "--config", IDEAL_PATH],
            "--a-l-max: expected a number",
        ),
        # U5: blamed a --core never given.
        (
            ["verify", "--controller", "lqr", "--a-l-max", "90", "--config", IDEAL_PATH],
            "--a-l-max 90: the level left",
        ),
        (
            [
                "verify",
                "--controller",
                "lqr",
                "--box",
                "z=-0.01:0.01,v_r=-0.01:0.01",
                "--config",
                IDEAL_PATH,
            ],
            "--box z=",
        ),
        # C8.
        (["policy-map", "--controller", "lqr", "--z=-1e308:1e308"], "within +-1000 m"),
        # C13: std::bad_alloc after 70 s.
        (
            ["simulate", "--controller", "lqr", "--backend", "aer", "--shots", "1000000000"],
            "more than the 1,000,000 a circuit may have on Aer",
        ),
        # U5: "expected A:B" instead of the limit.
        (["train", "--seeds", "0:100000"], "100,000 seeds, more than the 65,536"),
        (["train", "--seeds", ",".join(map(str, range(70000)))], "more than the 65,536"),
        # U5: printed "depolarizing=1".
        (
            ["simulate", "--controller", "lqr", "--noise", "depolarizing=1.0000000000000002"],
            "depolarizing=1.0000000000000002: expected a probability in [0, 1]",
        ),
        # U6: the last of repeated keys silently won.
        (["simulate", "--controller", "lqr", "--noise", "readout=0.1,readout=0"], "given twice"),
        (
            ["verify", "--controller", "lqr", "--box", "z=-1:1,z=-2:2", "--config", IDEAL_PATH],
            "--box: z: given twice",
        ),
    ],
)
def test_arguments_out_of_bounds_are_one_line_naming_the_limit(
    argv, message, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)  # where a command would write its runs/
    _refused(argv, capsys, message)
    assert not list(tmp_path.iterdir())


def test_the_same_agent_twice_is_refused_before_any_rollout(agent, tmp_path, monkeypatch, capsys):
    """C9: `compare --agent A --agent A` failed on duplicate labels after all the rollouts."""
    import lqrl.compare

    def no_rollout(*args, **kwargs):
        raise AssertionError("compared")

    monkeypatch.setattr(lqrl.compare, "compare", no_rollout)
    out = tmp_path / "cmp"
    argv = ["compare", "--scenario", "paper", "--out", str(out), "--agent", str(agent)]
    _refused([*argv, "--agent", str(agent / "agent.pt")], capsys, "is given twice")
    assert not out.exists()


def test_a_population_folder_with_a_foreign_member_name_compares_its_members(tmp_path, capsys):
    """C10: a population folder holding `seed-abc/`."""
    population = tmp_path / "P"
    argv = ["train", "--episodes", "1", *SET, "--workers", "1"]
    assert main([*argv, "--seeds", "0:2", "--out", str(population)]) == 0
    (population / "seed-abc").mkdir()
    (population / "seed-abc" / "agent.pt").write_bytes(b"not mine")
    from lqrl.compare import load_contenders  # what compare loads first, where it failed

    labels = [c.label for c in load_contenders([population])]
    assert len(labels) == 2 and all("LQRL quantum" in label for label in labels)
    assert [label.rsplit("(", 1)[1] for label in labels] == ["seed-0)", "seed-1)"]
    capsys.readouterr()


def test_a_worker_that_cannot_write_is_one_line(tmp_path, monkeypatch, capsys):
    """C4: a population into an --out it may not write: the worker's PermissionError
    traceback (as root, whom permissions do not stop, the refusal is forced)."""
    real = Path.mkdir

    def refused(self, *args, **kwargs):
        if self.name.startswith("seed-"):
            raise PermissionError(13, "Permission denied", str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", refused)
    population = tmp_path / "P"
    argv = ["train", "--episodes", "1", *SET, "--seeds", "0:2"]
    _refused([*argv, "--workers", "2", "--out", str(population)], capsys, "Permission denied")


# Experience -----------------------------------------------------------------------------


def test_baseline_checks_its_folder_before_training(tmp_path, monkeypatch, capsys):
    """U2: `baseline --out` onto a folder holding a run (or a file) trained first (a 200k-step
    SAC: 5 minutes) and refused after."""
    import lqrl.baselines.train as baseline_train

    def no_training(*args, **kwargs):
        raise AssertionError("trained")

    monkeypatch.setattr(baseline_train, "_train", no_training)
    sim = tmp_path / "sim"
    assert main(["simulate", "--controller", "zero", "--duration", "1", "--no-video",
                 "--out", str(sim)]) == 0  # fmt: skip
    capsys.readouterr()
    _refused(["baseline", "--algo", "sac", "--out", str(sim)], capsys, "holds a simulate run")
    (tmp_path / "file").write_text("x")
    _refused(["baseline", "--algo", "sac", "--out", str(tmp_path / "file")], capsys, "a file")


def test_a_dangling_symlink_out_is_named_as_such(tmp_path, capsys):
    """U5: a dangling-symlink --out said "File exists"."""
    link = tmp_path / "out"
    link.symlink_to(tmp_path / "gone")
    argv = ["simulate", "--controller", "zero", "--no-video", "--out", str(link)]
    _refused(argv, capsys, "symbolic link to", "which does not exist")


def test_sigterm_is_143_in_one_line_and_leaves_no_stage(tmp_path, capsys):
    """U3: SIGTERM exited 143 silently and left a `.lqrl-*.tmp` stage behind."""
    import os
    import signal
    import threading
    import time

    out = tmp_path / "sim"
    argv = ["simulate", "--controller", "lqr", "--duration", "1", "--fps", "5", "--out", str(out)]
    running = threading.Event()
    running.set()

    def terminate_in_the_stage() -> None:
        # The video is slow enough to be under way when the signal comes.
        deadline = time.monotonic() + 60
        while running.is_set() and time.monotonic() < deadline:
            if list(out.glob(".lqrl-*/*")):
                os.kill(os.getpid(), signal.SIGTERM)
                return
            time.sleep(0.01)

    previous = signal.signal(signal.SIGTERM, lambda *_: None)  # a late signal ends nothing
    watcher = threading.Thread(target=terminate_in_the_stage)
    watcher.start()
    try:
        code = main(argv)
    finally:
        running.clear()
        watcher.join()
        signal.signal(signal.SIGTERM, previous)
    err = capsys.readouterr().err
    assert code == 143, err
    assert err.count("\n") == 1 and "terminated; earlier results are as they were" in err, err
    assert not out.exists()
