"""jaxfuse ``params`` into the torch model and back.

A Dense kernel ``[in, out]`` is a Linear weight ``[out, in]``; jaxfuse's ``FusedLSTMCell``
stacks its gates in the order i, f, g, o of ``torch.nn.LSTMCell``, with the same equations
and one bias: it becomes ``bias_hh``, and ``bias_ih`` stays zero and frozen. FusionNet's
encoder is one Linear over [R_n, window, innovation features] here; jaxfuse holds its kernel
as two blocks, the window's and the step's ([R_n, innovation features]).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from jaxfuse import nets

from .model import TorchFusionModel


def _dense_layers(tm: TorchFusionModel) -> list[tuple[tuple[str, ...], nn.Linear]]:
    """(flax parameter path, Linear) of every Dense layer."""
    pairs = [(("motion_net", "MLP_0", f"Dense_{i}"), layer)
             for i, layer in enumerate(tm.motion_net.mlp.layers)]
    pairs.append((("motion_net", "Dense_0"), tm.motion_net.out))
    pairs += [(("measurement_net", "encoder", f"Dense_{i}"), layer)
              for i, layer in enumerate(tm.measurement_net.mlp.layers)]
    # flax names submodules in construction order, and nets.MeasurementClassifier writes
    # nn.Dense(3)(nn.relu(nn.Dense(hidden)(x))): the output layer is built first (Dense_0).
    pairs += [(("classifier", "Dense_1"), tm.classifier.hidden),
              (("classifier", "Dense_0"), tm.classifier.out)]
    pairs += [(("fusion_net", "decoder_mlp", f"Dense_{i}"), layer)
              for i, layer in enumerate(tm.fusion_net.decoder.layers)]
    pairs.append((("fusion_net", "output"), tm.fusion_net.out))
    return pairs


def _lstm_cells(tm: TorchFusionModel) -> list[tuple[tuple[str, ...], nn.LSTMCell]]:
    return [(("measurement_net", "cell"), tm.measurement_net.cell),
            (("fusion_net", "cell"), tm.fusion_net.cell)]


def _encoder_blocks(tm: TorchFusionModel) -> tuple[int, int]:
    """FusionNet's encoder reads [R_n, window, innovation features]; jaxfuse holds its
    kernel as the window block and the step block ([R_n, innovation features]): (width of
    R_n, of the window)."""
    return tm.measurement_net.cell.hidden_size, tm.motion_window * tm.motion_feature_dim


def _lookup(tree, path):
    for key in path:
        tree = tree[key]
    return tree


def _copy(target: torch.Tensor, value) -> None:
    value = torch.as_tensor(np.array(value, np.float32))
    if tuple(target.shape) != tuple(value.shape):
        raise ValueError(f"params: expected shape {tuple(target.shape)}, got {tuple(value.shape)}")
    target.copy_(value)


def load_params(tm: TorchFusionModel, params) -> None:
    """Copy a jaxfuse ``params`` pytree (``{"params": ...}``) into ``tm``'s weights."""
    tree = params["params"]
    with torch.no_grad():
        for path, linear in _dense_layers(tm):
            p = _lookup(tree, path)
            _copy(linear.weight, np.asarray(p["kernel"]).T)
            _copy(linear.bias, p["bias"])
        for path, cell in _lstm_cells(tm):
            p = _lookup(tree, path)
            _copy(cell.weight_ih, np.asarray(p["input_kernel"]).T)
            _copy(cell.weight_hh, np.asarray(p["hidden_kernel"]).T)
            _copy(cell.bias_hh, p["bias"])
            cell.bias_ih.zero_()
        fusion = tree["fusion_net"]
        dm, _ = _encoder_blocks(tm)
        step = np.asarray(fusion["step_block"]["kernel"])
        kernel = np.concatenate([step[:dm], fusion["window_block"]["kernel"], step[dm:]])
        _copy(tm.fusion_net.encoder.layers[0].weight, kernel.T)
        _copy(tm.fusion_net.encoder.layers[0].bias, fusion["step_block"]["bias"])


def jaxfuse_tree(tm: TorchFusionModel, of: Callable[[torch.Tensor], torch.Tensor | None]):
    """A pytree shaped like jaxfuse's ``params`` holding ``of(parameter)`` as numpy: the
    weights (``of=lambda p: p``) or their gradients (``of=lambda p: p.grad``)."""
    def get(p):
        return of(p).detach().cpu().numpy()

    tree: dict = {}

    def put(path, leaves):
        node = tree
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = leaves

    for path, linear in _dense_layers(tm):
        put(path, {"kernel": get(linear.weight).T, "bias": get(linear.bias)})
    for path, cell in _lstm_cells(tm):
        put(path, {"input_kernel": get(cell.weight_ih).T, "hidden_kernel": get(cell.weight_hh).T,
                   "bias": get(cell.bias_hh)})
    encoder = tm.fusion_net.encoder.layers[0]
    kernel = get(encoder.weight).T
    dm, window = _encoder_blocks(tm)
    put(("fusion_net", "window_block"), {"kernel": kernel[dm : dm + window]})
    put(("fusion_net", "step_block"), {
        "kernel": np.concatenate([kernel[:dm], kernel[dm + window :]]),
        "bias": get(encoder.bias),
    })
    return {"params": tree}


def from_jaxfuse(model: nets.FusionModel, params, device: torch.device | str = "cpu"):
    """The torch model of a jaxfuse model, with ``params`` copied in (evaluation mode)."""
    tm = TorchFusionModel(model)
    load_params(tm, params)
    return tm.to(device).eval()
