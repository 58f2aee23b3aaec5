"""The perception CNN on ONNX Runtime: the same network and weights as
`BendingPerception.forward_full`, exported in memory, for the sensor in the loop.

    from perception.inference import BendingPerception
    from perception.runtime import OnnxCNN
    model = BendingPerception.load("loop-A")
    cnn = OnnxCNN(model, num_threads=1)
    probs, markers_mm, uncertainty_mm, novelty = cnn(model.preprocess(frames).numpy())

Why: for one frame on one CPU thread ONNX Runtime runs loop-A's forward in 1.5 ms
where PyTorch's eager forward takes 3.4 ms (a slow day of the 2-core development
machine, one run); with preprocessing and the plausibility check a frame takes 0.7 of
torch's time (`python benchmarks/bench_perception_loop.py` prints both). Outputs equal
PyTorch's within float32 rounding (tests/test_runtime.py). Exporting takes about 2 s,
once per model and thread count in a process.
"""

from __future__ import annotations

import contextlib
import io
import os
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np

if TYPE_CHECKING:
    from .inference import BendingPerception

BACKENDS = ("onnxruntime", "torch")


def softmax(logits: np.ndarray) -> np.ndarray:
    """Row-wise softmax (N, K) in float32, as `torch.softmax(logits, dim=1)` (a row with
    a non-finite logit gives NaN without a warning, as torch does)."""
    z = np.asarray(logits, dtype=np.float32)
    with np.errstate(invalid="ignore", over="ignore"):
        e = np.exp(z - z.max(axis=1, keepdims=True))
        return e / e.sum(axis=1, keepdims=True)


def check_num_threads(value: Any, name: str = "num_threads", zero: str = "one per CPU this process may run on") -> int:
    """`value` as a thread count (an integer >= 0, not a bool), or a ValueError naming it."""
    if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 0):
        raise ValueError(f"{name} must be an integer >= 0 (0: {zero}), got {value!r}")
    return int(value)


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with `n` torch threads (0: leave torch's setting as it is), restoring the
    setting afterwards (torch's thread count is process-wide)."""
    import torch

    before = torch.get_num_threads()
    if n and n != before:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if n and n != before:
            torch.set_num_threads(before)


def available_cpus() -> int:
    """CPUs this process may run on (its affinity where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS, Windows
        return max(1, os.cpu_count() or 1)


class OnnxCNN:
    """`BendingPerception.forward_full` on ONNX Runtime's CPU provider.

    `num_threads`: intra-op threads of the session (0: one per CPU this process may run
    on, `os.sched_getaffinity`; ONNX Runtime's own default would pin a thread to every
    physical core whatever the process's affinity). The session's threads are its own
    (no process-wide setting such as torch's is touched) and do not spin while idle, so
    they leave the cores to the processes that render when several run on one machine."""

    def __init__(self, perception: BendingPerception, num_threads: int = 1) -> None:
        try:
            import onnx  # noqa: F401  (torch's exporter writes with it)
            import onnxruntime as ort
        except ImportError as exc:
            raise ImportError(
                f"the CNN's ONNX Runtime backend needs the onnx and onnxruntime packages (dependencies of "
                f"softfinger: pip install onnx onnxruntime), or choose perception_backend='torch': {exc}"
            ) from exc
        num_threads = check_num_threads(num_threads)
        buf = io.BytesIO()
        perception.export_onnx(buf)
        options = ort.SessionOptions()
        options.intra_op_num_threads = int(num_threads) or available_cpus()
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options.log_severity_level = 3  # errors only: its graph-optimisation notes are not for users
        self.session = ort.InferenceSession(buf.getvalue(), options, providers=["CPUExecutionProvider"])
        self.num_threads = int(num_threads)
        self.has_uncertainty = perception.has_uncertainty
        self._pressure_input = perception.pressure_input  # the model's check and scaling of pressures
        self.marker_scale_mm = perception.marker_scale_mm
        self.input_shape = (int(perception.metadata["input_channels"]), *(int(v) for v in perception.metadata["input_hw"]))

    def __call__(self, x: Any, pressure_kpa: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Probabilities (N, 4) float32, markers (N, 3, 3) mm float32, each marker's
        uncertainty (N, 3) mm and the novelty (N,) float64 (NaN without the uncertainty
        head) of a preprocessed batch (N, C, H, W) float32 (and, for a model that reads
        them, the chamber pressures (N, 4) in kPa): `forward_full`'s outputs."""
        arr = np.ascontiguousarray(x.numpy() if hasattr(x, "numpy") else x, dtype=np.float32)
        if arr.ndim != 4 or tuple(arr.shape[1:]) != self.input_shape:
            raise ValueError(f"expected a preprocessed batch (N, {', '.join(map(str, self.input_shape))}), got {arr.shape}")
        feeds = {"image": arr}
        pressure = self._pressure_input(pressure_kpa, len(arr))
        if pressure is not None:
            feeds["pressure"] = pressure.numpy()
        outs = self.session.run(None, feeds)
        probs, markers = softmax(outs[0]), outs[1] * np.float32(self.marker_scale_mm)
        n = len(markers)
        if not self.has_uncertainty:
            return probs, markers, np.full((n, 3), np.nan), np.full(n, np.nan)
        novelty, uncertainty = outs[3], outs[4]
        return (probs, markers, uncertainty.astype(np.float64) * self.marker_scale_mm,
                novelty.astype(np.float64).reshape(n))


__all__ = ["BACKENDS", "OnnxCNN", "available_cpus", "check_num_threads", "softmax", "torch_threads"]
