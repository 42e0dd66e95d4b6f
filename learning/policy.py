"""The recurrent student: geometry encoder + proprioception + held objects + command -> c^_t.

    x_t   = [E(P_t, Q_t), norm([s_t, c_t, o_t, b_t])]       encoder, proprio, command, held objects, blind u
    y_t   = LSTM_2x256(W_p x_t)                             linear projection to 256 first
    c^_t  = base_t + W_h y_t                                (12,) = (v_x, v_y, omega, eta, u_1..u_8)

``base_t`` (``residual=True``, the default) is the blind-equivalent part of the command: the
commanded (v, omega, eta) and, for the arms, the blind pipeline's IK solution u^blind (also an
input, b_t above). In free space the teacher passes the blind command through, so the head
only learns the corrections. The head starts near zero, so an untrained student behaves like
the blind pipeline. ``residual=False`` predicts c^_t directly.

Variants that no shipped student uses were removed (git history keeps them): the first
students' residual on the current arm joints (``blind_input=False``), the previous executed
command as an input (``previous_input``, ``previous_base``), the RECAL encoder without its
distance bias or with relative values. ``from_spec`` refuses a checkpoint that needs one.

The three encoders share this wrapper; only ``encoder`` changes (paper, Baselines).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .features import BLIND_KEY, FEATURE_KEYS, FLAT_DIM, WBC_DIM, RunningNormalizer, blind_equivalent, flat_vector
from .pointnet_encoder import PointNetEncoder
from .recal_encoder import RecalEncoder
from .voxel_encoder import VoxelEncoder

ENCODERS: dict[str, type[nn.Module]] = {
    RecalEncoder.name: RecalEncoder,
    PointNetEncoder.name: PointNetEncoder,
    VoxelEncoder.name: VoxelEncoder,
}

Hidden = tuple[torch.Tensor, torch.Tensor]

#: The policy spec's format: 2 since the removal of the fields below (a spec without
#: ``version`` is 1, written before it: there a missing field meant the value listed below).
SPEC_VERSION = 2
#: Architecture fields of older policy specs that this version no longer builds: the value the
#: network this class builds has (a spec that stores it loads, the field ignored) and the
#: value a version-1 spec without the field meant. Any other value is refused (``check_removed``).
REMOVED_SPEC_FIELDS: dict[str, tuple[object, object]] = {
    "blind_input": (True, False),        # absent: a checkpoint from before the blind input
    "previous_input": (False, False),
    "previous_base": (False, None),      # absent: previous_input's value (the first such students)
}
#: The same for the RECAL encoder's kwargs.
REMOVED_RECAL_FIELDS: dict[str, tuple[object, object]] = {
    "distance_bias": (True, False),      # absent: a checkpoint from before the distance bias
    "relative_values": (False, False),
}


def check_removed(values: dict, fields: dict[str, tuple[object, object]], where: str = "",
                  missing: dict | None = None) -> dict:
    """``values`` without the removed ``fields``; ValueError naming the field (and ``where``,
    e.g. the checkpoint's path) when one holds another value than the one still built.
    missing: what a field not in ``values`` meant (a version-1 spec: the fields' listed values,
    overridden by this dict); None: the value still built (a current spec never writes them)."""
    kept = dict(values)
    for name, (built, old_default) in fields.items():
        if name in kept:
            value = kept.pop(name)
        else:
            value = built if missing is None else missing.get(name, old_default)
        if value != built:
            stored = "absent" if name not in values else repr(value)
            raise ValueError(f"{name}: {where + ' ' if where else ''}needs {name}={value!r} ({stored} in its "
                             f"spec), a variant this version no longer builds (only {name}={built!r}; git history "
                             "has the code)")
    return kept


def make_encoder(name: str, **kwargs) -> nn.Module:
    """An encoder by name: "recal", "pointnet" or "voxel"."""
    if name not in ENCODERS:
        raise ValueError(f"encoder: expected one of {sorted(ENCODERS)}, got {name!r}")
    return ENCODERS[name](**kwargs)


class RecurrentPolicy(nn.Module):
    """Feature dict (B, T, ...) -> WBC command vectors (B, T, 12), with an LSTM state per lane.

    encoder: an encoder module (with ``name``, ``config``, ``out_dim``) or its name;
    proj_dim: the projection before the LSTM; hidden_size, num_layers: the LSTM. Every student
    reads the blind WBC command (feature ``BLIND_KEY``) and adds its head to it.
    """

    def __init__(self, encoder: nn.Module | str = "recal", proj_dim: int = 256, hidden_size: int = 256,
                 num_layers: int = 2, residual: bool = True, encoder_kwargs: dict | None = None):
        super().__init__()
        if isinstance(encoder, str):
            encoder = make_encoder(encoder, **(encoder_kwargs or {}))
        self.encoder = encoder
        flat_dim = FLAT_DIM + 8  # + the blind command's arm joints
        self.normalizer = RunningNormalizer(flat_dim)
        self.proj = nn.Linear(encoder.out_dim + flat_dim, proj_dim)
        self.lstm = nn.LSTM(proj_dim, hidden_size, num_layers=num_layers, batch_first=True)
        self.head = nn.Linear(hidden_size, WBC_DIM)
        self.residual = bool(residual)
        self.hidden_size, self.num_layers = hidden_size, num_layers
        self._spec = dict(version=SPEC_VERSION, encoder=encoder.name, encoder_kwargs=dict(encoder.config), proj_dim=proj_dim,
                          hidden_size=hidden_size, num_layers=num_layers, residual=self.residual)
        # Small head: an untrained residual student starts at the blind-equivalent command.
        nn.init.normal_(self.head.weight, std=0.01)
        nn.init.zeros_(self.head.bias)

    def spec(self) -> dict[str, Any]:
        """Everything ``from_spec`` needs to rebuild the architecture (stored in checkpoints)."""
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self._spec.items()}

    @classmethod
    def from_spec(cls, spec: dict[str, Any], where: str = "") -> "RecurrentPolicy":
        """The policy a ``spec()`` describes. Specs of older checkpoints load when their removed
        fields (``REMOVED_SPEC_FIELDS``, ``REMOVED_RECAL_FIELDS``) hold the value still built;
        otherwise ValueError naming the field and ``where`` (the checkpoint's path)."""
        old = spec.get("version", 1) < SPEC_VERSION   # there a missing field meant its old default
        if spec.get("version", 1) > SPEC_VERSION:
            raise ValueError(f"version: {where + ' ' if where else ''}holds a policy spec of version "
                             f"{spec['version']}, newer than this code's {SPEC_VERSION}")
        spec = check_removed({k: v for k, v in spec.items() if k != "version"}, REMOVED_SPEC_FIELDS, where,
                             missing={"previous_base": spec.get("previous_input", False)} if old else None)
        encoder_kwargs = spec.pop("encoder_kwargs", None)
        if spec.get("encoder") == "recal":
            encoder_kwargs = check_removed(encoder_kwargs or {}, REMOVED_RECAL_FIELDS, where, {} if old else None)
        return cls(spec.pop("encoder"), encoder_kwargs=encoder_kwargs, **spec)

    @property
    def feature_keys(self) -> tuple[str, ...]:
        """The feature-dict keys this policy reads."""
        return FEATURE_KEYS + (BLIND_KEY,)

    def flat_inputs(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The un-normalised flat vector (..., normaliser dim) this policy reads."""
        return flat_vector(batch)

    def initial_hidden(self, batch_size: int, device=None) -> Hidden:
        shape = (self.num_layers, batch_size, self.hidden_size)
        return torch.zeros(shape, device=device), torch.zeros(shape, device=device)

    def _encode(self, batch: dict[str, torch.Tensor], return_attention: bool):
        """Projected inputs (B, T, proj_dim) of the LSTM, and the attention or None."""
        b, t = batch["proprio"].shape[:2]

        def flat(key):
            x = batch[key]
            return x.reshape(b * t, *x.shape[2:])

        args = (flat("points"), flat("points_mask"), flat("queries"), flat("query_mask"))
        attention = None
        if return_attention:
            if not isinstance(self.encoder, RecalEncoder):
                raise ValueError(f"return_attention: only the recal encoder has attention, not {self.encoder.name!r}")
            feat, attention = self.encoder(*args, return_attention=True)
            attention = attention.reshape(b, t, *attention.shape[1:])
        else:
            feat = self.encoder(*args)
        x = torch.cat([feat.reshape(b, t, -1), self.normalizer(self.flat_inputs(batch))], dim=-1)
        return self.proj(x), attention

    def _output(self, y: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        out = self.head(y)
        return out + blind_equivalent(batch) if self.residual else out

    def forward(self, batch: dict[str, torch.Tensor], hidden: Hidden | None = None,
                reset: torch.Tensor | None = None, return_attention: bool = False):
        """Run over sequences: every tensor in ``batch`` is (B, T, ...).

        hidden: (h, c), each (num_layers, B, hidden_size), or None for zeros; reset (B,) bool
        zeroes the state of lanes that start a new episode. Returns (c^ (B, T, 12), hidden),
        and the RECAL attention (B, T, heads, 37, N + 1) third with ``return_attention``.
        """
        b = batch["proprio"].shape[0]
        if hidden is None:
            hidden = self.initial_hidden(b, batch["proprio"].device)
        elif reset is not None:
            keep = (~reset.bool()).to(hidden[0].dtype).view(1, b, 1)
            hidden = (hidden[0] * keep, hidden[1] * keep)
        x, attention = self._encode(batch, return_attention)
        y, hidden = self.lstm(x, hidden)
        out = self._output(y, batch)
        if return_attention:
            return out, hidden, attention
        return out, hidden

    def _lstm_step(self, x: torch.Tensor, hidden: Hidden) -> tuple[torch.Tensor, Hidden]:
        """One time step of ``self.lstm`` written out with F.linear (same weights, same maths).

        At batch 1 on CPU the fused oneDNN LSTM costs about 0.35 ms per layer in call
        overhead; four small matrix-vector products are several times cheaper.
        """
        h0, c0 = hidden
        hs, cs = [], []
        for layer in range(self.num_layers):
            gates = (F.linear(x, getattr(self.lstm, f"weight_ih_l{layer}"), getattr(self.lstm, f"bias_ih_l{layer}"))
                     + F.linear(h0[layer], getattr(self.lstm, f"weight_hh_l{layer}"), getattr(self.lstm, f"bias_hh_l{layer}")))
            i, f, g, o = gates.chunk(4, dim=-1)   # PyTorch's gate order
            c = torch.sigmoid(f) * c0[layer] + torch.sigmoid(i) * torch.tanh(g)
            x = torch.sigmoid(o) * torch.tanh(c)
            hs.append(x)
            cs.append(c)
        return x, (torch.stack(hs), torch.stack(cs))

    def step(self, features: dict[str, torch.Tensor], hidden: Hidden | None = None,
             return_attention: bool = False):
        """One control step for (B, ...) features (batch 1 at deployment): (c^ (B, 12), hidden[, attention]).

        Equal (to float rounding) to ``forward`` over a sequence of length 1.
        """
        b = features["proprio"].shape[0]
        if hidden is None:
            hidden = self.initial_hidden(b, features["proprio"].device)
        seq = {k: v.unsqueeze(1) for k, v in features.items()}
        x, attention = self._encode(seq, return_attention)
        y, hidden = self._lstm_step(x[:, 0], hidden)
        out = self._output(y, features)
        if return_attention:
            return out, hidden, attention[:, 0]
        return out, hidden


class StepModule(nn.Module):
    """``policy.step`` over positional tensors, the features in the order of ``keys`` and then
    the hidden state's two tensors: what the TorchScript tracer and the ONNX exporter take."""

    def __init__(self, policy: RecurrentPolicy, keys: tuple[str, ...]):
        super().__init__()
        self.policy, self.keys = policy, tuple(keys)

    def forward(self, *tensors: torch.Tensor):
        features = dict(zip(self.keys, tensors[:-2]))
        out, (h, c) = self.policy.step(features, (tensors[-2], tensors[-1]))
        return out, h, c


class FrozenStep:
    """``policy.step`` at inference as frozen TorchScript graphs: the same maths (outputs equal
    to float32 rounding, 3e-8 measured) without the Python dispatch of some 200 small ops per
    step (0.3 ms of 1.5 at batch 1, 1280 points, one thread, measured on this CPU).

    One graph per input signature (keys, shapes, dtypes), traced on its first call with the
    weights of that moment: build a new one after changing the weights. Where tracing fails it
    warns once and runs ``policy.step`` from then on (``failed`` says so)."""

    def __init__(self, policy: RecurrentPolicy):
        self.policy = policy
        self.graphs: dict[tuple, Any] = {}
        self.failed = False

    def __call__(self, features: dict[str, torch.Tensor], hidden: Hidden | None = None):
        """(c^ (B, 12), hidden), as ``policy.step(features, hidden)``."""
        b = features["proprio"].shape[0]
        if hidden is None:
            hidden = self.policy.initial_hidden(b, features["proprio"].device)
        if self.failed:
            return self.policy.step(features, hidden)
        key = tuple((k, tuple(v.shape), v.dtype) for k, v in features.items())
        graph = self.graphs.get(key)
        with torch.no_grad():
            if graph is None:
                graph = self._trace(features, hidden)
                if graph is None:
                    return self.policy.step(features, hidden)
                self.graphs[key] = graph
            out, h, c = graph(*features.values(), *hidden)
        return out, (h, c)

    def _trace(self, features, hidden):
        import warnings

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # TorchScript's deprecation and tracer notes
                module = StepModule(self.policy, tuple(features)).eval()
                traced = torch.jit.trace(module, (*features.values(), *hidden), check_trace=False)
                return torch.jit.optimize_for_inference(torch.jit.freeze(traced))
        except Exception as exc:  # noqa: BLE001 - any tracing failure falls back to eager
            warnings.warn(f"FrozenStep: tracing failed ({exc!r}); running policy.step")
            self.failed = True
            return None
