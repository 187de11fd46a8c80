"""Third-party predictors plug in through the ``bevenv.predictors`` entry-point group."""

from __future__ import annotations

import sys
import textwrap

import pytest

from bevenv import predictor as predictor_module
from bevenv.predictor import Predictor, available_predictors, make_predictor

PLUGIN = '''
import numpy as np
from bevenv.predictor import Predictor
from bevenv.types import FUTURE_STEPS, NUM_MODES, Forecast


class StandStill(Predictor):
    name = "stand_still"

    def predict(self, inputs):
        n = len(inputs.target_ids)
        rows = [list(inputs.history.track_ids).index(i) for i in inputs.target_ids]
        now = inputs.history.xy[rows, -1]
        traj = np.broadcast_to(now[:, None, None], (n, NUM_MODES, FUTURE_STEPS, 2)).astype(np.float32)
        return Forecast(inputs.target_ids, traj, np.full((n, NUM_MODES), 1 / NUM_MODES, np.float32))
'''


@pytest.fixture
def plugin_on_path(tmp_path, monkeypatch):
    """A module and an installed-looking dist-info that advertises it, on sys.path."""
    (tmp_path / "bevenv_test_plugin.py").write_text(PLUGIN)
    dist = tmp_path / "bevenv_test_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: bevenv-test-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(textwrap.dedent("""\
        [bevenv.predictors]
        stand_still = bevenv_test_plugin:StandStill
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    # A fresh registry and entry-point scan, both restored after the test.
    monkeypatch.setattr(predictor_module, "_REGISTRY", dict(predictor_module._REGISTRY))
    monkeypatch.setattr(predictor_module, "_entry_points_loaded", False)
    monkeypatch.delitem(sys.modules, "bevenv_test_plugin", raising=False)


def test_make_predictor_finds_an_entry_point(plugin_on_path):
    assert "stand_still" in available_predictors()
    made = make_predictor("stand_still")
    assert isinstance(made, Predictor) and type(made).__module__ == "bevenv_test_plugin"


def test_entry_point_predictor_runs_in_an_eval(plugin_on_path, tmp_path):
    from bevenv.eval.runner import evaluate

    result = evaluate(["Roundabout"], ["stand_still"], episodes=1, steps=52, out=tmp_path / "eval", progress=False)
    assert {r["predictor"] for r in result.records} == {"stand_still"}
    assert all(r["n_samples"] > 0 for r in result.records)
