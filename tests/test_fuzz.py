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
