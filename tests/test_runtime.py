"""The CNN on ONNX Runtime (the perceived observation's default backend) gives torch's
outputs, on the frames the environments render."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import softfinger_env  # noqa: F401
from perception.inference import BendingPerception
from perception.runtime import BACKENDS, OnnxCNN, softmax
from softfinger_env.envs.perceived import DEFAULT_PERCEPTION_BACKEND, PERCEPTION_BACKENDS, Perceiver


@pytest.fixture(scope="module")
def frames():
    """CNN views of a random-step rollout: rest, bends, transients."""
    env = gym.make("SoftFingerReach-v0", obs_mode="image")
    obs, _ = env.reset(seed=7)
    out = [obs["image"]]
    for a in np.random.default_rng(7).uniform(-1, 1, (23, 4)).astype(np.float32):
        obs, *_ = env.step(a)
        out.append(obs["image"])
    env.close()
    return np.stack(out)


@pytest.mark.parametrize("name", ["loop-A", "default-B"])
def test_onnx_runtime_gives_torchs_outputs_on_rendered_frames(frames, name):
    model = BendingPerception.load(name)
    x = model.preprocess(frames)
    probs_t, markers_t, unc_t, nov_t = model.forward_full(x)
    probs_o, markers_o, unc_o, nov_o = OnnxCNN(model, num_threads=1)(x)
    assert probs_o.dtype == probs_t.dtype == np.float32 and markers_o.dtype == markers_t.dtype
    assert markers_o.shape == (len(frames), 3, 3) and probs_o.shape == (len(frames), 4)
    # Float32 rounding of the same graph: markers within 1e-3 mm, probabilities 1e-5.
    np.testing.assert_allclose(markers_o, markers_t, atol=1e-3)
    np.testing.assert_allclose(probs_o, probs_t, atol=1e-5)
    np.testing.assert_array_equal(probs_o.argmax(axis=1), probs_t.argmax(axis=1))
    if model.has_uncertainty:
        np.testing.assert_allclose(unc_o, unc_t, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(nov_o, nov_t, rtol=1e-4)
        assert np.isfinite(unc_o).all() and (unc_o > 0).all()
    else:
        assert np.isnan(unc_o).all() and np.isnan(nov_o).all() and unc_o.shape == (len(frames), 3)
    # The markers move across the rollout (a constant output would also match a constant).
    assert np.ptp(markers_o[:, 2], axis=0).max() > 10.0


def test_a_batch_is_each_frame_on_its_own_and_a_wrong_input_is_refused(frames):
    model = BendingPerception.load("loop-A")
    cnn = OnnxCNN(model, num_threads=1)
    x = model.preprocess(frames[:5]).numpy()
    batch = cnn(x)
    for i in range(5):
        one = cnn(x[i : i + 1])
        for b, o in zip(batch, one):
            np.testing.assert_allclose(b[i : i + 1], o, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"expected a preprocessed batch \(N, 3, 115, 224\)"):
        cnn(x[0])
    with pytest.raises(ValueError, match="num_threads"):
        OnnxCNN(model, num_threads=-1)
    with pytest.raises(ValueError, match="num_threads"):
        OnnxCNN(model, num_threads=True)


def test_softmax_is_torchs():
    logits = np.random.default_rng(0).normal(0, 30, (50, 4)).astype(np.float32)
    np.testing.assert_allclose(softmax(logits), torch.softmax(torch.from_numpy(logits), dim=1).numpy(), atol=1e-7)


def test_the_environment_reads_the_same_markers_on_either_backend(monkeypatch):
    from softfinger_env.envs import perceived

    assert PERCEPTION_BACKENDS == BACKENDS == ("onnxruntime", "torch") and DEFAULT_PERCEPTION_BACKEND == "onnxruntime"
    sessions: list[tuple[str, int]] = []
    real = perceived._onnx

    def spy(path, threads):
        sessions.append((path, threads))
        return real(path, threads)

    monkeypatch.setattr(perceived, "_onnx", spy)
    envs = {b: gym.make("SoftFingerReach-v0", obs_mode="perception", perception_backend=b) for b in BACKENDS}
    assert all(e.unwrapped._perceiver.backend == b for b, e in envs.items())
    firsts = {b: e.reset(seed=4) for b, e in envs.items()}
    steps = [firsts]
    for a in np.random.default_rng(4).uniform(-1, 1, (6, 4)).astype(np.float32):
        steps.append({b: e.step(a) for b, e in envs.items()})
    # Seven frames each: the ONNX env ran its session on all seven, the torch env never.
    assert sessions == [(envs["onnxruntime"].unwrapped._perceiver.path, 1)] * 7
    for step in steps:
        (o_ort, *_, i_ort), (o_t, *_, i_t) = step["onnxruntime"], step["torch"]
        np.testing.assert_allclose(o_ort["markers"], o_t["markers"], atol=1e-5)  # 1e-3 mm
        np.testing.assert_allclose(o_ort["direction_probs"], o_t["direction_probs"], atol=1e-5)
        np.testing.assert_allclose(o_ort["uncertainty"], o_t["uncertainty"], atol=1e-5)
        np.testing.assert_array_equal(o_ort["target"], o_t["target"])
        assert i_ort["perception_plausible"] == i_t["perception_plausible"]
        assert i_ort["perception_error_mm"] == pytest.approx(i_t["perception_error_mm"], abs=1e-3)
    for e in envs.values():
        e.close()
    with pytest.raises(ValueError, match="perception_backend must be one of .*'tensorflow'"):
        gym.make("SoftFingerReach-v0", obs_mode="perception", perception_backend="tensorflow")
    with pytest.raises(ValueError, match="perception_backend"):
        Perceiver("loop-A", backend="onnx")


def test_a_missing_runtime_says_what_to_install_or_choose(monkeypatch):
    import sys

    model = BendingPerception.load("default-B")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # as if it were not installed
    with pytest.raises(ImportError, match=r"pip install onnx onnxruntime\), or choose perception_backend='torch'"):
        OnnxCNN(model)


def test_a_model_without_a_fitted_novelty_gives_nan_novelty_for_any_batch(frames):
    import copy

    model = copy.deepcopy(BendingPerception.load("loop-A"))
    model.net.novelty_scale.zero_()  # as a run whose novelty model was never fitted
    x = model.preprocess(frames[:3])
    probs_t, markers_t, unc_t, nov_t = model.forward_full(x)
    probs_o, markers_o, unc_o, nov_o = OnnxCNN(model, num_threads=1)(x)
    assert nov_o.shape == nov_t.shape == (3,) and np.isnan(nov_o).all() and np.isnan(nov_t).all()
    np.testing.assert_allclose(unc_o, unc_t, rtol=1e-4, atol=1e-4)  # the head's predicted error alone
    np.testing.assert_allclose(markers_o, markers_t, atol=1e-3)


def test_zero_threads_is_one_per_cpu_the_process_may_use():
    import os

    from perception.runtime import available_cpus

    cnn = OnnxCNN(BendingPerception.load("default-B"), num_threads=0)
    assert cnn.session.get_session_options().intra_op_num_threads == available_cpus()
    if hasattr(os, "sched_getaffinity"):
        assert available_cpus() == len(os.sched_getaffinity(0))


def test_vector_makers_refuse_a_bad_backend_before_starting_workers():
    import multiprocessing

    from softfinger_env.envs.perceived import make_perceived_vec

    before = len(multiprocessing.active_children())
    with pytest.raises(ValueError, match="perception_backend must be one of"):
        make_perceived_vec("SoftFingerReach-v0", num_envs=2, perception_backend="onnx")
    with pytest.raises(ValueError, match="perception_threads must be an integer >= 0"):
        make_perceived_vec("SoftFingerReach-v0", num_envs=2, perception_threads=-1)
    from agents.vec_env import make_perceived_sb3_vec

    with pytest.raises(ValueError, match="perception_backend must be one of"):
        make_perceived_sb3_vec("SoftFingerReach-v0", n_envs=2, perception_backend="onnx")
    assert len(multiprocessing.active_children()) == before


def test_softmax_of_a_non_finite_logit_is_nan_without_a_warning():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = softmax(np.array([[np.inf, 0.0, 0.0, 0.0], [1.0, 2.0, 3.0, 4.0]], np.float32))
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()


@pytest.mark.parametrize("name", ["loop-AP48k", "loop-A"])
def test_the_exported_graph_is_one_torch_export_can_trace(frames, name):
    """The TorchScript ONNX exporter is deprecated; its successor (torch.onnx.export with
    dynamo=True, which needs onnxscript) first traces the graph with torch.export, which
    cannot branch on a buffer's value. The all-heads module decides at construction
    whether the novelty is fitted, so torch.export traces it, with a dynamic batch, to
    the outputs of the model itself (fitted and unfitted novelty alike)."""
    import copy

    from perception.inference import _AllHeads

    for fitted in (True, False):
        model = copy.deepcopy(BendingPerception.load(name))
        if not fitted:
            model.net.novelty_scale.zero_()
        x = model.preprocess(frames[:3])
        p = torch.full((3, 4), 0.3) if model.reads_pressure else None
        args = (x[:2],) + ((p[:2],) if p is not None else ())  # batch 1 would be specialised
        batch = torch.export.Dim("batch")
        exported = torch.export.export(_AllHeads(model.net).eval(), args,
                                       dynamic_shapes=tuple({0: batch} for _ in args))
        with torch.no_grad():
            got = exported.module()(x, *(() if p is None else (p,)))
            logits, markers, log_var = model.net.forward_all(x, p)
            uncertainty, novelty = model.net.uncertainty(model.net.features(x, p), log_var)
        for a, b in zip(got, (logits, markers, log_var, novelty, uncertainty)):
            np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-5, atol=1e-5, equal_nan=True)
        assert bool(torch.isnan(got[3]).all()) == (not fitted)
