"""``ocptune tune --enqueue FILE`` and ``--constraints`` on a SQLite study of ``pendulum1``.

Each check reads the stored study back through Optuna (the trials' borders, their order,
the spec the workers read), not the CLI's own summary; runs are cut to 0.1 s of simulated
time and use the in-process path (``--workers 1``).
"""

from __future__ import annotations

import json
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pytest

from ocptune.service.cli import main
from ocptune.storage import make_storage
from ocptune.tuner.space import derive_space
from ocptune.tuner.spec import StudySpec
from ocptune.tuner.study import create_study, study_spec
from tests.test_cli_tune import QUICK  # the quick pendulum1 space and 0.1 s runs

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

#: two configurations of the QUICK space, one by borders and one by lengths
CONFIGS = [
    {"n_nodes": 1, "borders": [0.0, 0.2, 0.6, 1.2]},
    {"n_nodes": 2, "lengths": [0.4, 0.5]},
]


def _tune(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(["tune", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def _file(tmp_path: Path, content: Any, name: str = "grids.json") -> Path:
    path = tmp_path / name
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return path


def _trials(url: str, name: str) -> list[optuna.trial.FrozenTrial]:
    study = optuna.load_study(study_name=name, storage=make_storage(url))
    return sorted(study.get_trials(deepcopy=False), key=lambda t: t.number)


def _base(tmp_path: Path, name: str, trials: int) -> list[str]:
    url = f"sqlite:///{tmp_path / 'studies.db'}"
    return ["--study", name, "--storage", url, "--trials", str(trials), *QUICK]


def test_enqueued_configurations_are_the_first_trials_and_a_resume_adds_none(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    name = f"enq-{uuid.uuid4().hex[:8]}"
    url = f"sqlite:///{tmp_path / 'studies.db'}"
    grids = _file(tmp_path, CONFIGS)
    argv = [*_base(tmp_path, name, 3), "--artifacts", str(tmp_path / "a"), "--enqueue", str(grids)]
    code, _, err = _tune(capsys, *argv, "--json")
    assert code == 0, err
    trials = _trials(url, name)
    assert len(trials) == 3
    # the first two are the file's, in its order: their simulated borders are the given ones
    np.testing.assert_allclose(trials[0].user_attrs["borders"], CONFIGS[0]["borders"])
    np.testing.assert_allclose(trials[1].user_attrs["borders"], [0.0, 0.4, 0.9])
    assert trials[0].params["n_nodes"] == 1 and trials[1].params["n_nodes"] == 2
    assert "fixed_params" in trials[0].system_attrs and "fixed_params" not in trials[2].system_attrs

    # the same command again resumes: nothing new is enqueued or evaluated
    code, out, err = _tune(capsys, *argv, "--json")
    assert code == 0, err
    assert json.loads(out)["evaluated"] == 0 and len(_trials(url, name)) == 3


def test_a_resumed_study_enqueues_only_the_configurations_it_has_no_trial_of(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # created (with one configuration enqueued) but not run, as by a `tune` interrupted
    # after its baseline; resumed by `tune --enqueue` without spec options
    name = f"res-{uuid.uuid4().hex[:8]}"
    url = f"sqlite:///{tmp_path / 'studies.db'}"
    given = {"intervals": (1, 3), "length_bounds": (0.1, 1.0), "horizon_bounds": (0.3, 2.0)}
    spec = StudySpec(
        scenarios=("pendulum1",),
        sim_time=0.1,
        space=derive_space(("pendulum1",), {}, given),
        n_trials=4,
    )
    create_study(name, make_storage(url, create_tables=True), spec, enqueue=CONFIGS[:1])
    more = _file(tmp_path, [*CONFIGS, {"n_nodes": 2, "lengths": [1.0]}])
    argv = ["--study", name, "--storage", url, "--artifacts", str(tmp_path / "a")]
    code, _, err = _tune(capsys, *argv, "--enqueue", str(more))
    assert code == 0, err
    trials = _trials(url, name)
    assert len(trials) == 4
    assert sum("fixed_params" in t.system_attrs for t in trials) == 3  # not 4: one was there
    np.testing.assert_allclose(trials[0].user_attrs["borders"], CONFIGS[0]["borders"])
    np.testing.assert_allclose(trials[1].user_attrs["borders"], [0.0, 0.4, 0.9])
    np.testing.assert_allclose(trials[2].user_attrs["borders"], [0.0, 1.0])
    assert [t.params["n_nodes"] for t in trials[:3]] == [1, 2, 2]


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (
            "[{'n_nodes': 1}]",
            "is not JSON: Expecting property name enclosed in double quotes at line 1",
        ),
        ({"n_nodes": 1, "lengths": [0.5]}, "must hold a non-empty JSON list of configurations"),
        ([], "must hold a non-empty JSON list"),
        ([CONFIGS[0], 3], "entry 1 must be an object"),
        (
            [CONFIGS[0], {"n_nodes": 1, "lengths": [5.0]}],
            "`enqueue[1]` {'n_nodes': 1, 'lengths': [5.0]} is not a configuration of the "
            "study's search space",
        ),
        ([{"n_nodes": 1, "lengths": [0.5], "bogus": 1}], "unknown keys ['bogus']"),
        # fault testing: json's RecursionError as a traceback (issue 26, item 8)
        ("[" * 100_000 + "]" * 100_000, "nests its JSON too deep to read"),
    ],
    ids=[
        "not-json",
        "an-object",
        "empty",
        "not-an-object",
        "outside-the-space",
        "unknown-key",
        "too-deep",
    ],
)
def test_a_bad_enqueue_file_exits_2_and_stores_no_study(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: Any, message: str
) -> None:
    name = f"bad-{uuid.uuid4().hex[:8]}"
    grids = _file(tmp_path, content)
    code, _, err = _tune(capsys, *_base(tmp_path, name, 3), "--enqueue", str(grids))
    assert code == 2
    assert message in err
    db = tmp_path / "studies.db"
    if db.exists():  # nothing of the study was stored
        assert name not in optuna.get_all_study_names(storage=make_storage(f"sqlite:///{db}"))


def test_a_missing_enqueue_file_is_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "nowhere.json"
    code, _, err = _tune(capsys, *_base(tmp_path, "m", 3), "--enqueue", str(missing))
    assert code == 2 and f"`--enqueue {missing}` cannot be read" in err
    assert not (tmp_path / "studies.db").exists()  # refused before the storage is opened


def test_more_new_configurations_than_the_remaining_budget_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    name = f"budget-{uuid.uuid4().hex[:8]}"
    url = f"sqlite:///{tmp_path / 'studies.db'}"
    art = ["--artifacts", str(tmp_path / "a")]
    assert _tune(capsys, *_base(tmp_path, name, 2), *art)[0] == 0
    grids = _file(tmp_path, CONFIGS)
    code, _, err = _tune(capsys, *_base(tmp_path, name, 2), *art, "--enqueue", str(grids))
    assert code == 2
    assert "has budget for 0 more trials, but 2 of the 2 enqueued configurations are new" in err
    assert len(_trials(url, name)) == 2  # nothing enqueued


def test_constraints_is_stored_in_the_spec_and_a_resume_must_agree(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    name = f"con-{uuid.uuid4().hex[:8]}"
    url = f"sqlite:///{tmp_path / 'studies.db'}"
    art = ["--artifacts", str(tmp_path / "a")]
    code, _, err = _tune(capsys, *_base(tmp_path, name, 2), *art, "--constraints")
    assert code == 0, err
    study = optuna.load_study(study_name=name, storage=make_storage(url))
    assert study_spec(study).constraints is True
    # every completed trial carries the constraint values Optuna's samplers read
    done = [t for t in study.get_trials() if t.state.name == "COMPLETE"]
    assert done and all(len(t.constraints) == 2 for t in done)
    # resuming without the flag keeps the stored spec
    assert _tune(capsys, *_base(tmp_path, name, 2), *art)[0] == 0

    plain = f"plain-{uuid.uuid4().hex[:8]}"
    assert _tune(capsys, *_base(tmp_path, plain, 1), *art)[0] == 0
    code, _, err = _tune(capsys, *_base(tmp_path, plain, 1), *art, "--constraints")
    assert code == 2
    assert "constraints: stored False, given True" in err


def test_help_explains_enqueue_and_constraints(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _tune(capsys, "--help")
    assert code == 0
    assert "--enqueue FILE" in out and '"borders": [0, 0.6, 2.1, 4.6]' in out
    assert "--constraints" in out and "leaves them out of the Pareto front" in " ".join(out.split())
