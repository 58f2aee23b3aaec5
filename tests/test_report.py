"""softfinger report on a tiny budget: every experiment's figure and table, numbers that
are the models' own on the stored test sets, resume and refusal of another config."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agents.report import ReportConfig, metrics, run_report

TINY = ReportConfig(quick=True, n_train=40, n_test=8, epochs=1, lambdas=(0.1, 1.0), latency_frames=5, curve_frames=4,
                    backend="local")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "r"
    path = run_report(out, TINY, progress=False, say=lambda s: None)
    return out, path.read_text(), json.loads((out / "report.json").read_text())


def test_every_figure_is_written_and_named_in_the_report(report):
    out, md, summary = report
    names = ["fig4e", "fig5", "fig6", "fig7", "fig8", "fig9", "fig10", "fig11"]
    assert sorted(summary["figures"]) == sorted(names)
    for key in names:
        f = out / summary["figures"][key]
        assert f.is_file() and f.stat().st_size > 5000
        assert f"]({f.name})" in md
    for title in ("Fig. 5", "Fig. 6", "Figs. 7-8", "Fig. 9", "Figs. 10-11", "§4.3: latency", "Fig. 4(e)"):
        assert f"## {title}" in md
    assert "**Quick setting**" in md and "Paper:" in md


def test_the_reported_numbers_are_the_models_own_on_the_test_sets(report):
    from agents.report import _predict
    from perception.dataset import load_dataset
    from perception.inference import BendingPerception

    out, md, summary = report
    model = BendingPerception.load(out / "runs" / "B-realistic")
    again = metrics(_predict(model, load_dataset(out / "data" / "test-dark-realistic")))
    stored = summary["results"]["B-realistic"]["dark-realistic"]
    assert stored["marker_error_mean_mm"] == pytest.approx(again["marker_error_mean_mm"])
    assert stored["confusion"] == again["confusion"]
    row = [line for line in md.splitlines() if line.startswith("| B | realistic |")][0]
    assert f"{stored['marker_error_mean_mm']:.2f} mm" in row
    # the realistic camera's datasets really went through the sensor: their frames differ from the ideal ones
    ideal = load_dataset(out / "data" / "test-dark-ideal").load_image(0).astype(float)
    real = load_dataset(out / "data" / "test-dark-realistic").load_image(0).astype(float)
    assert real.mean() > 2 * ideal.mean()  # auto-exposure lifts the dark frame


def test_a_finished_report_is_not_run_again_and_another_config_is_refused(report):
    out, md, summary = report
    said = []
    run_report(out, TINY, progress=False, say=said.append)
    assert said == [f"{out}: the report is already complete; nothing to do"]
    with pytest.raises(ValueError, match="another configuration"):
        run_report(out, ReportConfig(quick=True, n_train=41, n_test=8, epochs=1, lambdas=(0.1, 1.0)), progress=False)


def test_metrics_count_directions_and_errors_as_defined():
    true = np.zeros((4, 3, 3))
    pred = true.copy()
    pred[0, 2] = [3.0, 4.0, 0.0]  # 5 mm off at the tip of frame 0
    probs = np.eye(4)[[0, 1, 3, 3]]  # frame 2 (true "left") read as "right"
    m = metrics({"probs": probs, "markers": pred, "true": true, "direction": np.array([0, 1, 2, -1])})
    assert m["n_with_direction"] == 3 and m["direction_accuracy"] == pytest.approx(2 / 3)
    assert m["confusion"][2][3] == 1 and m["confusion"][0][0] == 1
    assert m["per_marker_mean_mm"] == pytest.approx([0.0, 0.0, 5.0 / 4])
    assert m["per_direction"]["up"]["mean_mm"] == pytest.approx([0.0, 0.0, 5.0])


def test_bad_report_settings_name_the_value():
    with pytest.raises(ValueError, match="lambdas"):
        ReportConfig(lambdas=(0.1, 3.0)).resolved()
    with pytest.raises(ValueError, match="n_test"):
        ReportConfig(n_test=2).resolved()
