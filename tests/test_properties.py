"""Property-based tests: arbitrary arrays into the environment, the preprocessing and the
perception give valid outputs or a clear ValueError, never a crash of another kind or
an output outside its space."""

from __future__ import annotations

import gymnasium as gym
import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import softfinger_env  # noqa: F401
from perception.inference import BendingPerception
from perception.preprocess import CropScale, MethodA, MethodB

DTYPES = st.sampled_from([np.bool_, np.int8, np.int64, np.uint8, np.float16, np.float32, np.float64, np.complex64])
ANY_ARRAY = DTYPES.flatmap(lambda dt: hnp.arrays(dt, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5)))
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def env():
    e = gym.make("SoftFingerReach-v0", obs_mode="state")
    yield e
    e.close()


@SETTINGS
@given(action=ANY_ARRAY)
def test_step_takes_any_array_or_refuses_it_clearly(env, action):
    env.reset(seed=0)
    try:
        obs, reward, terminated, truncated, info = env.step(action)
    except ValueError as exc:
        assert "shape (4,)" in str(exc)
        return
    assert action.shape == (4,) and action.dtype.kind in "iuf"
    assert env.observation_space.contains(obs) and np.isfinite(reward)


@SETTINGS
@given(action=hnp.arrays(np.float64, 4, elements=st.floats(-1e6, 1e6)))
def test_any_finite_action_is_clipped_into_the_chambers_range(env, action):
    env.reset(seed=0)
    _, _, _, _, info = env.step(action)
    assert np.all(info["pressure_kpa"] >= 0) and np.all(info["pressure_kpa"] <= 100.0 + 1e-9)


IMAGES = st.one_of(
    hnp.arrays(np.uint8, st.sampled_from([(480, 640, 3), (115, 224, 3), (479, 640, 3), (480, 640), (480, 640, 4), (10, 10, 3)])),
    hnp.arrays(st.sampled_from([np.float32, np.int16]), st.sampled_from([(480, 640, 3), (115, 224, 3)])),
)


@settings(max_examples=25, deadline=None)
@given(image=IMAGES)
def test_preprocessing_gives_its_shape_or_refuses_the_image(image):
    for method, channels in ((MethodA(), 3), (MethodB(), 1)):
        try:
            x = method(image)
        except ValueError as exc:
            assert "expected" in str(exc)
            continue
        assert image.dtype == np.uint8 and image.shape in ((480, 640, 3), (115, 224, 3))
        assert x.shape == (channels, 115, 224) and x.dtype == np.float32 and 0.0 <= x.min() and x.max() <= 1.0
        if channels == 1:
            assert set(np.unique(x)) <= {0.0, 1.0}
    assert CropScale()(np.zeros((480, 640, 3), np.uint8)).shape == (115, 224, 3)


@pytest.fixture(scope="module")
def model():
    return BendingPerception.load("default-B")


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(images=st.one_of(IMAGES, hnp.arrays(np.uint8, st.sampled_from([(2, 115, 224, 3), (0, 480, 640, 3), (1, 2, 3, 4, 5)]))))
def test_predict_gives_probabilities_and_a_plausibility_flag_or_refuses_the_input(model, images):
    try:
        out = model.predict(images)
    except ValueError as exc:
        assert "expected" in str(exc)
        return
    probs = np.atleast_2d(out.probabilities)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-5)
    assert np.all(np.isfinite(out.markers_mm)) and np.asarray(out.plausible).dtype == bool
