"""Fuzzing the input boundary: random configs, lead-profile CSVs and logs end in exit 0 or 2,
at most one bounded line on stderr, no traceback, and nothing written on exit 2."""

import json
from pathlib import Path

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from lqrl.cli import MAX_MESSAGE, main
from lqrl.config import Config, config_from_dict
from lqrl.errors import InputError
from lqrl.sim import LOG_COLUMNS

pytestmark = pytest.mark.usefixtures("one_thread")

FIELDS = [
    (section, name)
    for section, model in Config.model_fields.items()
    for name in model.annotation.model_fields
]
"""Every (section, field) of the config."""

VALUES = st.one_of(
    st.integers(-(10**20), 10**20),
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from([0, 1, -1, 0.05, 1e-300, 1e300, 2**63, "1", "0.1", "", "ngsim", "paper"]),
    st.booleans(),
    st.none(),
    st.text(max_size=20),
    st.lists(st.floats(-50, 50, allow_nan=False), max_size=4),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)


@st.composite
def configs(draw) -> dict:
    data: dict = {}
    for section, name in draw(st.lists(st.sampled_from(FIELDS), max_size=4, unique=True)):
        data.setdefault(section, {})[name] = draw(VALUES)
    if draw(st.booleans()):
        data[draw(st.text(max_size=8))] = draw(VALUES)
    return data


def _cheap(data: dict) -> bool:
    """Whether a config that validates runs in well under a second."""
    try:
        cfg = config_from_dict(data)
    except InputError:
        return True
    return cfg.plant.duration / cfg.plant.dt <= 2000 and not cfg.scenario.name.startswith("ngsim")


def _check(code: int, err: str, folder: Path | None = None) -> None:
    assert code in (0, 2), err
    assert "Traceback" not in err
    if code == 2:
        assert err.count("\n") == 1 and len(err) <= MAX_MESSAGE + 40, err
        if folder is not None:
            assert not folder.exists()


def _run(argv: list[str], capsys) -> tuple[int, str]:
    try:
        code = main(argv)
    except SystemExit as exit_:
        code = int(exit_.code)
    return code, capsys.readouterr().err


FUZZ = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@FUZZ
@given(data=configs())
def test_configs(data, tmp_path_factory, capsys) -> None:
    assume(_cheap(data))
    root = tmp_path_factory.mktemp("cfg")
    path = root / "cfg.json"
    path.write_text(json.dumps(data))
    out = root / "out"
    code, err = _run(
        [
            "simulate",
            "--controller",
            "zero",
            "--no-video",
            "--config",
            str(path),
            "--out",
            str(out),
        ],
        capsys,
    )
    _check(code, err, out)


NUMBERS = st.one_of(
    st.floats(-100, 100, allow_nan=False),
    st.sampled_from(["nan", "inf", "-1", "abc", "", "1e12", "0", "3.5"]),
)


@st.composite
def csv_texts(draw, columns: tuple[str, ...]) -> str:
    header = draw(st.lists(st.sampled_from([*columns, "junk", "profile_id"]), max_size=6))
    rows = draw(
        st.lists(st.lists(NUMBERS, min_size=len(header), max_size=len(header)), max_size=12)
    )
    if draw(st.booleans()):  # well formed, so the checks past the header and the runs happen
        header = list(dict.fromkeys(["t", *columns, *header]))
        fill = draw(st.lists(st.sampled_from([0, 1]), min_size=len(header), max_size=len(header)))
        rows = [[i * 0.05, 10.0 + i % 3, *fill[2:]] for i in range(len(rows))]
    lines = [",".join(header), *(",".join(map(str, row)) for row in rows)]
    return "\n".join(lines) + draw(st.sampled_from(["\n", "", "\x00", ",\n"]))


@FUZZ
@given(text=csv_texts(("t", "v_l", "a_l")))
def test_lead_profile_csvs(text, tmp_path_factory, capsys) -> None:
    path = tmp_path_factory.mktemp("csv") / "lead.csv"
    path.write_text(text)
    code, err = _run(["controllers", "--scenario", str(path)], capsys)
    _check(code, err)


@FUZZ
@given(text=csv_texts(LOG_COLUMNS))
def test_logs(text, tmp_path_factory, capsys) -> None:
    path = tmp_path_factory.mktemp("log") / "simulation_log.csv"
    path.write_text(text)
    code, err = _run(["analyze", str(path), "--plots"], capsys)
    _check(code, err)
    assert (path.parent / "simulation_plots.png").exists() == (code == 0)


# The files a run folder holds: a baseline's model.zip and obs_norm.json, a sweep spec, and
# the manifest that says which files a command may replace.

JSON = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(10**6), 10**6),
        st.floats(allow_nan=True, allow_infinity=True),
        st.text(max_size=8),
    ),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)
"""Any JSON value, small."""


@pytest.fixture(scope="module")
def baseline(tmp_path_factory) -> Path:
    from tests.helpers import write_baseline

    folder = tmp_path_factory.mktemp("baseline") / "sac"
    write_baseline(folder)
    return folder


def _copy(source: Path, target: Path, members: dict | None = None) -> None:
    import zipfile

    target.mkdir()
    for item in source.iterdir():
        if item.name != "model.zip":
            (target / item.name).write_bytes(item.read_bytes())
    with (
        zipfile.ZipFile(source / "model.zip") as src,
        zipfile.ZipFile(target / "model.zip", "w") as dst,
    ):
        for info in src.infolist():
            payload = (members or {}).get(info.filename, src.read(info))
            dst.writestr(info.filename, payload)


KWARGS = st.fixed_dictionaries(
    {},
    optional={
        "net_arch": st.one_of(
            st.lists(st.integers(-2, 40_000), max_size=4),
            st.dictionaries(
                st.sampled_from(["pi", "qf", "vf", "x"]), st.lists(st.integers(0, 64), max_size=3)
            ),
            JSON,
        ),
        "use_sde": JSON,
        "log_std_init": JSON,
        "n_critics": st.one_of(st.integers(-1, 10), JSON),
        "activation_fn": JSON,
    },
)


@FUZZ
@given(
    kwargs=KWARGS,
    extra=st.dictionaries(
        st.sampled_from(["env", "payload", "verbose", "_last_obs"]), JSON, max_size=2
    ),
    policy=st.one_of(st.none(), st.binary(max_size=64)),
)
def test_model_zips(kwargs, extra, policy, baseline, tmp_path_factory, capsys) -> None:
    import zipfile

    root = tmp_path_factory.mktemp("model")
    with zipfile.ZipFile(baseline / "model.zip") as archive:
        data = json.loads(archive.read("data"))
    data = {**data, "policy_kwargs": kwargs, **extra}
    members = {"data": json.dumps(data).encode()}
    if policy is not None:
        members["policy.pth"] = policy
    _copy(baseline, root / "forged", members)
    out = root / "out"
    argv = ["simulate", "--agent", str(root / "forged"), "--no-video", "--duration", "1"]
    code, err = _run([*argv, "--out", str(out)], capsys)
    _check(code, err, out)


@FUZZ
@given(
    norm=st.dictionaries(
        st.sampled_from(["mean", "var", "epsilon", "clip_obs", "enabled", "x"]),
        JSON | st.lists(st.floats(), min_size=3, max_size=3),
        max_size=6,
    )
)
def test_obs_norms(norm, baseline, tmp_path_factory, capsys) -> None:
    root = tmp_path_factory.mktemp("norm")
    _copy(baseline, root / "forged")
    given_norm = {**json.loads((baseline / "obs_norm.json").read_text()), **norm}
    (root / "forged" / "obs_norm.json").write_text(json.dumps(given_norm))
    out = root / "out"
    argv = ["simulate", "--agent", str(root / "forged"), "--no-video", "--duration", "1"]
    code, err = _run([*argv, "--out", str(out)], capsys)
    _check(code, err, out)


SPEC_FIELDS = ("name", "description", "config", "set", "grid", "random", "seeds", "metric",
               "checkpoint_every", "other")  # fmt: skip


@st.composite
def specs(draw) -> dict:
    spec: dict = {}
    for name in draw(st.lists(st.sampled_from(SPEC_FIELDS), max_size=6, unique=True)):
        if name == "grid":
            spec[name] = draw(
                st.one_of(
                    JSON,
                    st.dictionaries(
                        st.sampled_from([n for s, n in FIELDS[:20]] + ["train.lr", "train.seed"]),
                        st.lists(VALUES, max_size=3),
                        max_size=3,
                    ),
                )
            )
        elif name == "random":
            space = st.dictionaries(
                st.sampled_from(["train.lr", "policy.init_spread", "x.y"]),
                st.one_of(
                    JSON,
                    st.builds(
                        lambda kind, values: {kind: values},
                        st.sampled_from(["uniform", "log_uniform", "choice"]),
                        st.lists(VALUES, max_size=3),
                    ),
                ),
                max_size=2,
            )
            spec[name] = draw(
                st.fixed_dictionaries({"samples": st.integers(-1, 20_000), "space": space}) | JSON
            )
        elif name == "seeds":
            spec[name] = draw(st.sampled_from(["0:2", "3:1", "0:100000", "a", "1,1", "0"]) | JSON)
        else:
            spec[name] = draw(JSON if name != "name" else st.sampled_from(["ok", "a b", ""]) | JSON)
    return spec


@FUZZ
@given(spec=specs())
def test_sweep_specs(spec, tmp_path_factory, capsys, monkeypatch) -> None:
    """Every spec ends in one line (here Ray is not there to start: a spec that passes all its
    checks ends at the start-up fault, exit 2, with no folder left)."""
    from lqrl import sweep as sweep_module
    from lqrl.errors import Fault

    def no_ray(address):
        raise Fault("no Ray while fuzzing")

    monkeypatch.setattr(sweep_module, "_start_ray", no_ray)
    root = tmp_path_factory.mktemp("spec")
    (root / "spec.json").write_text(json.dumps(spec))
    out = root / "out"
    code, err = _run(["sweep", str(root / "spec.json"), "--out", str(out)], capsys)
    assert code == 2, err
    _check(code, err, out)


NAMES = ("agent.pt", "config.json", "population.csv", "seed-0", "simulation_log.csv",
         "thesis.tex", "data", ".lqrl-0123456789ab.tmp", ".lqrl-notes", "seed-x")  # fmt: skip
"""Names a folder may hold: a simulation's files, another kind's, a user's, lqrl's leftovers
and names that only look like them."""


@st.composite
def folders(draw) -> dict:
    """A folder's entries (name -> file content, or a dict for a folder) and its manifest
    (None: none; else any JSON, mostly a manifest of some kind naming some of the names)."""
    entries = {}
    for name in draw(st.lists(st.sampled_from(NAMES), max_size=5, unique=True)):
        entries[name] = draw(st.one_of(st.binary(max_size=8), st.just({"inner.txt": b"mine"})))
    manifest = draw(
        st.one_of(
            st.none(),
            st.builds(
                lambda kind, names: {"kind": kind, "entries": names},
                st.sampled_from(["population", "simulate", "train", "nonsense"]),
                st.lists(st.sampled_from(NAMES), max_size=4, unique=True),
            ),
            JSON,
        )
    )
    return {"entries": entries, "manifest": manifest}


def _tree(folder: Path) -> dict[str, bytes | None]:
    return {
        str(p.relative_to(folder)): p.read_bytes() if p.is_file() else None
        for p in folder.rglob("*")
    }


COMMANDS = {
    "simulate": ["simulate", "--controller", "zero", "--duration", "0.5", "--no-video"],
    "train": [
        "train",
        "--episodes",
        "1",
        "--set",
        "train.batch=2",
        "--set",
        "train.duration=0.5",
        "--set",
        "plant.duration=0.5",
    ],
}


@settings(FUZZ, max_examples=15)
@given(
    folder=folders(),
    kind=st.sampled_from(sorted(COMMANDS)),
    overwrite=st.booleans(),
    fresh=st.booleans(),
)
def test_no_command_deletes_a_path_it_did_not_create(
    folder, kind, overwrite, fresh, tmp_path_factory, capsys
) -> None:
    """Whatever a folder holds and its manifest says, a command removes or changes only what a
    run of its own kind wrote there (the entries of a manifest of its kind, lqrl's leftovers),
    and only when it succeeds; everything else, and everything beside it, stays byte for byte.
    A fresh --out is made below a folder that holds a file of the user's."""
    from lqrl.files import KNOWN_FILES, TEMP_NAME

    root = tmp_path_factory.mktemp("owned")
    (root / "a").mkdir()
    (root / "a" / "keep.txt").write_text("beside")
    out = root / "a" / ("new/run" if fresh else "run")
    if not fresh:
        out.mkdir()
        for name, content in folder["entries"].items():
            if isinstance(content, dict):
                (out / name).mkdir()
                for inner, data in content.items():
                    (out / name / inner).write_bytes(data)
            else:
                (out / name).write_bytes(content)
        if folder["manifest"] is not None:
            (out / "lqrl-run.json").write_text(json.dumps(folder["manifest"]))
    before = _tree(root)
    argv = [*COMMANDS[kind], *(["--overwrite"] if overwrite else []), "--out", str(out)]
    code, err = _run(argv, capsys)
    _check(code, err, out if fresh else None)
    after = _tree(root)
    manifest, names = folder["manifest"], set(folder["entries"])
    if manifest is None:
        # Written before manifests: a training run is recognised by its agent.pt.
        owned = set(KNOWN_FILES[kind]) if kind == "train" and "agent.pt" in names else set()
    elif isinstance(manifest, dict) and manifest.get("kind") == kind:
        owned = set(manifest["entries"]) | {"lqrl-run.json"}
    else:
        owned = set()
    inside = out.relative_to(root)
    for path, content in before.items():
        if after.get(path, "gone") == content:
            continue
        parts = Path(path).relative_to(inside).parts if Path(path).is_relative_to(inside) else ()
        assert code == 0 and parts, (path, err)
        assert parts[0] in owned or TEMP_NAME.fullmatch(parts[0]), (path, owned, err)
