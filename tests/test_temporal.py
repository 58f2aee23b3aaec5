"""The marker filter over time (perception.temporal): its features, history, refusals and fit, by value."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from perception.inference import resolve_weights
from perception.temporal import (LAGS, N_FEATURES, STIFFNESS_PRIOR, Episode, FilterError, FilterNet, MarkerFilter,
                                 file_sha256, fit_filter, fit_uncertainty, resolve_filter, sequence_features)

BASE = "loop-AP120k-bent"


def _meta(base: str = BASE, mirror: bool = True) -> dict:
    return {"format": "softfinger-marker-filter", "version": 1, "hidden": 8, "base_model": base,
            "base_model_sha256": file_sha256(resolve_weights(base)), "mirror_average": mirror}


def _filter(seed: int | None = None, bias_mm: float = 0.0) -> MarkerFilter:
    """A filter whose output is `bias_mm` on every coordinate (seed None) or random weights."""
    net = FilterNet(8)
    with torch.no_grad():
        if seed is None:
            for p in net.parameters():
                p.zero_()
            net.mlp[-1].bias.fill_(bias_mm / 100.0)
        else:
            g = torch.Generator().manual_seed(seed)
            for p in net.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.3)
    return MarkerFilter(net, _meta())


def _walk(n_steps: int, n_envs: int = 1, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    markers = np.cumsum(rng.normal(0, 2.0, (n_steps, n_envs, 3, 3)), axis=0) + np.array([0, 0, 40.0])
    pressure = rng.uniform(0, 100, (n_steps, n_envs, 4))
    return markers, pressure


def test_zero_filter_passes_the_cnn_markers_and_a_bias_adds_in_mm():
    m, p = _walk(3)
    for bias, want in ((0.0, m), (2.5, m + 2.5)):
        stream = _filter(None, bias).stream(1)
        out = np.stack([stream(m[t], p[t]) for t in range(3)])
        np.testing.assert_allclose(out, want, atol=1e-6)  # the bias is float32


def test_features_hold_the_frame_the_lagged_changes_and_the_running_response():
    m, p = _walk(3)
    stream = _filter(None).stream(1)
    feats = [stream.features(m[t], p[t])[0][0] for t in range(3)]
    mm, pp = m[:, 0].reshape(3, 9) / 100.0, p[:, 0] / 100.0
    f = feats[2]
    np.testing.assert_allclose(f[:9], mm[2])
    np.testing.assert_allclose(f[9:13], pp[2])
    # lag 1 then lag 2: the change from one and from two steps back
    np.testing.assert_allclose(f[13:22], mm[2] - mm[1])
    np.testing.assert_allclose(f[22:26], pp[2] - pp[1])
    np.testing.assert_allclose(f[26:35], mm[2] - mm[0])
    np.testing.assert_allclose(f[35:39], pp[2] - pp[0])
    # the first step of an episode reads as standing still
    np.testing.assert_allclose(feats[0][13:39], 0.0)
    net = np.stack([pp[:, 3] - pp[:, 2], pp[:, 1] - pp[:, 0]], axis=1)
    den = STIFFNESS_PRIOR + (net ** 2).sum()
    lat = m[:, 0].reshape(3, 3, 3)[:, :2, :2] / 100.0  # the 40 and 70 mm markers' x, y
    for k in range(2):
        np.testing.assert_allclose(f[39 + k], (lat[:, k] * net).sum() / den)
    np.testing.assert_allclose(f[41], np.log(den))
    assert len(f) == N_FEATURES == 42 and LAGS == (1, 2)


def test_reset_of_one_env_starts_its_history_afresh_and_leaves_the_other():
    m, p = _walk(6, n_envs=2)
    filt = _filter(seed=1)
    stream = filt.stream(2)
    for t in range(4):
        stream(m[t], p[t])
    stream.reset(np.array([True, False]))
    out = [stream(m[t], p[t]) for t in (4, 5)]
    fresh, cont = filt.stream(1), filt.stream(1)
    for t in range(4):
        cont(m[t, 1:], p[t, 1:])
    for j, t in enumerate((4, 5)):
        np.testing.assert_allclose(out[j][0], fresh(m[t, :1], p[t, :1])[0], atol=1e-12)
        np.testing.assert_allclose(out[j][1], cont(m[t, 1:], p[t, 1:])[0], atol=1e-12)
    # the random weights do move the markers: the comparison above is not between copies
    assert np.abs(out[1] - m[5]).max() > 1.0
    with pytest.raises(ValueError, match=r"one entry per env \(2\)"):
        stream.reset(np.array([True]))


def test_a_non_finite_or_inactive_row_passes_unchanged_and_leaves_its_history():
    m, p = _walk(4, n_envs=2)
    filt = _filter(seed=2)
    stream, ref = filt.stream(2), filt.stream(2)
    for t in range(2):
        stream(m[t], p[t])
        ref(m[t], p[t])
    bad = m[2].copy()
    bad[0, 2, 1] = np.nan
    out = stream(bad, p[2], active=np.array([True, False]))
    assert np.isnan(out[0, 2, 1]) and np.array_equal(out[0][np.isfinite(out[0])], bad[0][np.isfinite(bad[0])])
    np.testing.assert_array_equal(out[1], m[2, 1])  # inactive: as given
    # both rows' history is as if step 2 had not happened
    np.testing.assert_allclose(stream(m[3], p[3]), ref(m[3], p[3]), atol=1e-12)


def test_sequence_features_are_the_streams():
    m, p = _walk(5)
    ep = Episode(m[:, 0], p[:, 0], m[:, 0])
    stream = _filter(None).stream(1)
    feats, ok = sequence_features(ep)
    np.testing.assert_allclose(feats, np.stack([stream.features(m[t], p[t])[0][0] for t in range(5)]))
    assert ok.all()
    p2 = p.copy()
    p2[2, 0, 1] = np.nan  # a step with a non-finite pressure takes no part
    assert sequence_features(Episode(m[:, 0], p2[:, 0], m[:, 0]))[1].tolist() == [True, True, False, True, True]


def test_save_load_round_trip_and_refusals(tmp_path):
    filt = _filter(seed=3)
    path = filt.save(tmp_path / "f" / "filter.pt")
    back = MarkerFilter.load(tmp_path / "f")  # a run folder
    m, p = _walk(3)
    a, b = filt.stream(1), back.stream(1)
    for t in range(3):
        np.testing.assert_allclose(a(m[t], p[t]), b(m[t], p[t]), atol=1e-12)
    back.check_base(resolve_weights(BASE), True, "test")  # its own CNN, read its way
    with pytest.raises(FilterError, match=r"corrects 'loop-AP120k-bent' read mirror-averaged.*'.*loop-A\.pt' read mirror"):
        back.check_base(resolve_weights("loop-A"), True, "test")
    with pytest.raises(FilterError, match=r"not '.*loop-AP120k-bent\.pt' read once"):
        back.check_base(resolve_weights(BASE), False, "test")
    meta = json.loads(path.with_suffix(".json").read_text())
    path.with_suffix(".json").write_text(json.dumps({**meta, "version": 99}))
    with pytest.raises(FilterError, match="version 99"):
        MarkerFilter.load(path)
    with pytest.raises(FilterError, match="no marker filter at"):
        resolve_filter(tmp_path / "nothing")
    bad = _filter(seed=3)
    with torch.no_grad():
        bad.net.mlp[0].weight[0, 0] = float("nan")
    with pytest.raises(FilterError, match="NaN or infinite"):
        bad.save(tmp_path / "bad.pt")


def test_fit_learns_a_lag_error_and_is_deterministic():
    # A CNN whose tip reading trails the motion: its tip is off by half the 70 mm
    # marker's change since the last step (a hidden tip that lags the visible part). The
    # filter sees that change (a feature) and should take most of the error away.
    rng = np.random.default_rng(0)
    eps = []
    for _ in range(34):
        true, p = _walk(60, seed=int(rng.integers(1 << 30)))
        true = true[:, 0]
        cnn = true.copy()
        cnn[1:, 2] -= 0.5 * (true[1:, 1] - true[:-1, 1])
        eps.append(Episode(cnn, p[:, 0], true))
    meta = {"base_model": BASE, "base_model_sha256": "0" * 64, "mirror_average": True}
    f1 = fit_filter(eps[:30], meta, hidden=32, epochs=60, batch_size=32, seed=5)
    f2 = fit_filter(eps[:30], meta, hidden=32, epochs=60, batch_size=32, seed=5)
    for (k, a), b in zip(f1.net.state_dict().items(), f2.net.state_dict().values()):
        assert torch.equal(a, b), k
    before, after = [], []
    for ep in eps[30:]:
        s = f1.stream(1)
        out = np.stack([s(m[None], q[None])[0] for m, q in zip(ep.cnn_markers_mm, ep.pressure_kpa)])
        before.append(np.linalg.norm(ep.cnn_markers_mm - ep.true_markers_mm, axis=-1)[:, 2])
        after.append(np.linalg.norm(out - ep.true_markers_mm, axis=-1)[:, 2])
    b, a = np.concatenate(before).mean(), np.concatenate(after).mean()
    assert a < 0.5 * b, (b, a)
    assert f1.metadata["fit"]["episodes"] == 30 and f1.metadata["base_model"] == BASE
    with pytest.raises(ValueError, match="must name the CNN"):
        fit_filter(eps, {"base_model": BASE})


def test_the_uncertainty_head_learns_where_the_filtered_markers_are_wrong_and_leaves_them_as_they_were(tmp_path):
    # A CNN whose tip is noisy in proportion to the up chamber's pressure (0-6 mm RMS) and
    # exact otherwise, under a filter that passes it unchanged (all weights 0): the
    # filtered error is that noise, which the head must predict from the pressures.
    rng = np.random.default_rng(1)
    eps = []
    for _ in range(44):
        true, p = _walk(60, seed=int(rng.integers(1 << 30)))
        true, p = true[:, 0], p[:, 0]
        cnn = true.copy()
        cnn[:, 2] += rng.normal(0.0, 1.0, (60, 3)) * (6.0 * p[:, :1] / 100.0) / np.sqrt(3.0)
        eps.append(Episode(cnn, p, true))
    zero = _filter(None)
    f1 = fit_uncertainty(zero, eps[:40], epochs=200, batch_size=64, seed=2)
    assert not zero.has_uncertainty and f1.has_uncertainty and f1.metadata["uncertainty"]["epochs"] == 200
    a, b = (fit_uncertainty(zero, eps[:5], epochs=3, seed=2) for _ in range(2))  # the same seed, the same head
    for (k, x), y in zip(a.net.state_dict().items(), b.net.state_dict().values()):
        assert torch.equal(x, y), k
    back = MarkerFilter.load(f1.save(tmp_path / "f.pt"))
    pred, err, noise = [], [], []
    for ep in eps[40:]:
        s, s1 = back.stream(1), f1.stream(1)
        for m, q, t in zip(ep.cnn_markers_mm, ep.pressure_kpa, ep.true_markers_mm):
            out, rms = s.step(m[None], q[None])
            np.testing.assert_array_equal(out, m[None])  # the head moves no marker
            np.testing.assert_allclose(rms, s1.step(m[None], q[None])[1], atol=1e-9)  # saved and loaded the same
            pred.append(rms[0, 2])
            err.append(np.linalg.norm(out[0, 2] - t[2]))
            noise.append(6.0 * q[0] / 100.0)
    pred, err, noise = map(np.asarray, (pred, err, noise))
    # it follows the noise it was fitted to, and is about right in size
    assert np.corrcoef(pred, noise)[0, 1] > 0.9
    assert 0.7 < np.sqrt((err ** 2).mean()) / np.sqrt((pred ** 2).mean()) < 1.4
    assert zero.stream(1).step(eps[0].cnn_markers_mm[:1], eps[0].pressure_kpa[:1])[1] is None


def test_fit_filter_with_uncertainty_epochs_gives_the_same_markers_as_without():
    m, p = _walk(40, seed=3)
    eps = [Episode(m[:, 0] + 1.0, p[:, 0], m[:, 0])]
    meta = {"base_model": BASE, "base_model_sha256": "0" * 64, "mirror_average": True}
    plain = fit_filter(eps, meta, hidden=8, epochs=3, seed=4)
    both = fit_filter(eps, meta, hidden=8, epochs=3, seed=4, uncertainty_epochs=2)
    assert both.has_uncertainty and both.metadata["uncertainty"]["epochs"] == 2 and "uncertainty" not in plain.metadata
    for k, v in plain.net.state_dict().items():
        assert torch.equal(v, both.net.state_dict()[k]), k
    with pytest.raises(ValueError, match="uncertainty epochs must be a positive integer, got 0"):
        fit_uncertainty(plain, eps, epochs=0)


def test_same_filter_tells_a_shipped_name_and_its_file_from_another_filter(tmp_path):
    from perception.temporal import WEIGHTS_DIR, same_filter

    assert same_filter("filter-AP120k-bent", WEIGHTS_DIR / "filter-AP120k-bent.pt")
    assert same_filter(None, None) and not same_filter("filter-AP120k-bent", None)
    assert not same_filter("filter-AP120k-bent", "filter-AP120k-bent-1320")
    with pytest.raises(FilterError, match="no marker filter at"):
        same_filter("filter-AP120k-bent", tmp_path / "nothing")
