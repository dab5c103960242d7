"""The milliseconds ``ocptune report`` gives beside J1 are the trial's own measured q95.

J1 is a trial's q95 over the baseline measured by the worker that ran it; the study's
stored baseline is another measurement (by ``tune``, before the workers start), which
differs from the worker's by run-to-run noise: J1 × the stored baseline's q95 is not the
trial's solve time. A real tiny study (``ocptune tune`` on 0.1 s of pendulum1, one worker
process) and its report: every millisecond figure printed or drawn for a trial is the q95
stored in its attrs.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import uuid

import numpy as np
import optuna
import pytest

from ocptune.service.cli import main
from ocptune.storage import make_storage
from ocptune.tuner.report import report_figures

pytestmark = [
    pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning"),
    pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning"),
]

QUICK = (
    "--scenarios", "pendulum1", "--sim-time", "0.1", "--intervals", "1,3",
    "--length-bounds", "0.1,1", "--horizon-bounds", "0.3,2",
)  # fmt: skip


def _main(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(list(argv))
    return code, out.getvalue()


@pytest.fixture(scope="module")
def reported(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("ms")
    url = f"sqlite:///{tmp / 'studies.db'}"
    name = f"ms-{uuid.uuid4().hex[:8]}"
    code, _ = _main(
        "tune", "--study", name, "--storage", url, "--trials", "4", "--workers", "1",
        *QUICK, "--artifacts", str(tmp / "art"), "--json", "--no-progress",
    )  # fmt: skip
    assert code == 0
    code, text = _main("report", "--study", name, "--storage", url, "--out", str(tmp / "r"))
    assert code == 0
    study = optuna.load_study(study_name=name, storage=make_storage(url))
    summary = json.loads((tmp / "r" / "summary.json").read_text())
    return {"study": study, "text": text, "summary": summary}


def own_q95_ms(trial: optuna.trial.FrozenTrial) -> float:
    """The trial's own 95 % quantile on the study's clock (CPU) [ms], from its attrs."""
    return 1e3 * float(trial.user_attrs["pendulum1"]["solve_cpu_time_q95_s"])


def printed_value(text: str, key: str) -> str:
    """The value of ``key`` in the report's ``key  value`` lines, its wrapped lines joined."""
    lines = text.splitlines()
    (start,) = [i for i, line in enumerate(lines) if line.startswith(f"{key} ")]
    parts = [lines[start][len(key) :].strip()]
    for line in lines[start + 1 :]:
        if not line.startswith(" ") or not line.strip():
            break
        parts.append(line.strip())
    return " ".join(parts)


def test_the_recommended_trials_milliseconds_are_its_own_q95(reported) -> None:
    study, text = reported["study"], reported["text"]
    rec = reported["summary"]["recommended"]
    assert rec is not None, "the study has no completed trial"
    trial = study.trials[rec["trial"]["number"]]
    line = printed_value(text, "recommended")
    values = [float(v) for v in re.findall(r"(\d+(?:\.\d+)?(?:e-?\d+)?) ms", line)]
    assert values, line
    for v in values:
        assert v == pytest.approx(own_q95_ms(trial), rel=5e-3), line
    # the premise: the worker's baseline is not the stored one, so J1 × it would differ
    local = 1e3 * trial.user_attrs["local_baseline_q95_s"]["pendulum1"]
    stored = 1e3 * study.user_attrs["baseline"]["pendulum1"]["solve_cpu_time_q95_s"]
    assert local != stored


def test_the_pareto_figure_lists_each_front_trial_with_its_own_q95(reported) -> None:
    study = reported["study"]
    fig = report_figures(study)["pareto.png"]
    front = {t.number for t in study.best_trials}
    labelled = {}
    for text in fig.legends[0].get_texts():
        m = re.fullmatch(r"(\d+): ([\d.]+) ms", text.get_text())
        if m:
            labelled[int(m.group(1))] = float(m.group(2))
    assert front <= set(labelled)  # and the filtered panel's front, if other trials
    for number, ms in labelled.items():
        assert ms == pytest.approx(own_q95_ms(study.trials[number]), rel=5e-3)
    # no axis maps J1 to milliseconds by one factor: the trials' baselines differ
    assert not any(ax.child_axes for ax in fig.axes)


def test_the_j1_study_explanation_says_what_is_true(reported) -> None:
    words = reported["summary"]["objectives"]["J1_study"]
    assert "equal to J1" not in words
    assert "noise" in words and "worker" in words
    # the table's J1_study is J1's q95 over the stored baseline: the trial's own numbers
    study = reported["study"]
    stored = study.user_attrs["baseline"]["pendulum1"]["solve_cpu_time_q95_s"]
    for row in reported["summary"]["pareto_trials"]:
        trial = study.trials[row["number"]]
        assert row["J1_study"] == pytest.approx(own_q95_ms(trial) / (1e3 * stored))
        assert row["pendulum1_q95_ms"] == pytest.approx(own_q95_ms(trial))
    assert np.isfinite([r["J1"] for r in reported["summary"]["pareto_trials"]]).all()
