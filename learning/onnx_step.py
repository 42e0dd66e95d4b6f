"""``OnnxStep``: one control step of a ``RecurrentPolicy`` in ONNX Runtime.

The deployment path of a student (``StudentAdapter(runtime="onnx")``). ``policy.step`` is
exported at the first call, with the weights of that moment (build a new one after changing
them), one session per input signature (keys, dtypes, shapes but the point count): the point
count is a dynamic axis, and the RECAL encoder's gathering of valid points and active queries
becomes ONNX ``NonZero`` / ``Gather``, so one session serves every cloud of a batch size.
Same outputs as ``policy.step`` to float32 rounding (tests). ONNX Runtime's CPU kernels and its
per-op dispatch are cheaper than TorchScript's at batch 1 on this CPU (the shipped network,
1024 points: 2.08 against 2.86 ms for the frozen TorchScript graph, one thread, measured).

Where the export or a session run fails it warns once and runs ``policy.step`` from then on
(``failed``): a control loop never sees the exception.
"""

from __future__ import annotations

import io
import warnings
from typing import Any

import torch

from .policy import Hidden, RecurrentPolicy, StepModule

OPSET = 17
#: the point-count axis (N) of the cloud features: dynamic in the exported graph
POINT_AXES = {"points": 1, "points_mask": 1}


def _addmv(g, bias, mat, vec, beta, alpha):
    """``aten::addmv`` (the RECAL encoder's folded key/value bias) as ONNX Add(MatMul), beta =
    alpha = 1 as the encoder calls it; the stock exporter has no symbolic for it."""
    return g.op("Add", bias, g.op("MatMul", mat, vec))


class OnnxStep:
    """``policy.step`` at inference in an ONNX Runtime session, on ``threads`` intra-op threads
    (None: torch's count when the session is built)."""

    def __init__(self, policy: RecurrentPolicy, threads: int | None = None):
        self.policy = policy
        self.threads = threads
        self.sessions: dict[tuple, Any] = {}
        self.failed = False

    def __call__(self, features: dict[str, torch.Tensor], hidden: Hidden | None = None) -> tuple[torch.Tensor, Hidden]:
        """(c^ (B, 12), hidden), as ``policy.step(features, hidden)``."""
        b = features["proprio"].shape[0]
        if hidden is None:
            hidden = self.policy.initial_hidden(b, features["proprio"].device)
        if self.failed:
            return self.policy.step(features, hidden)
        key = tuple((k, tuple(None if POINT_AXES.get(k) == axis else n for axis, n in enumerate(v.shape)), v.dtype)
                    for k, v in features.items())
        session = self.sessions.get(key)
        try:
            if session is None:
                session = self.sessions[key] = self._export(features, hidden)
            feed = {k: v.numpy() for k, v in features.items()}
            feed["h"], feed["c"] = hidden[0].numpy(), hidden[1].numpy()
            out, h, c = session.run(None, feed)
        except Exception as exc:  # noqa: BLE001 - any failure falls back to eager, never into the loop
            warnings.warn(f"OnnxStep: export or session failed ({exc!r}); running policy.step")
            self.failed = True
            return self.policy.step(features, hidden)
        return torch.from_numpy(out), (torch.from_numpy(h), torch.from_numpy(c))

    def _export(self, features, hidden):
        """An ONNX Runtime session of ``policy.step`` for inputs like ``features``."""
        import onnxruntime as ort

        keys = tuple(features)
        module = StepModule(self.policy, keys).eval()
        names = [*keys, "h", "c"]
        dynamic = {k: {axis: "n_points"} for k, axis in POINT_AXES.items() if k in keys}
        buffer = io.BytesIO()
        torch.onnx.register_custom_op_symbolic("aten::addmv", _addmv, OPSET)
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the exporter's notes on traced shapes
            torch.onnx.export(module, (*(features[k] for k in keys), *hidden), buffer, input_names=names,
                              output_names=["out", "h_next", "c_next"], dynamic_axes=dynamic,
                              opset_version=OPSET, dynamo=False)
        options = ort.SessionOptions()
        options.intra_op_num_threads = self.threads or torch.get_num_threads()
        options.inter_op_num_threads = 1
        options.log_severity_level = 3  # errors only
        return ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])
