"""Trained weights shipped with jaxfuse: a filter that runs without training first.

``default/`` holds the model the main job (``python train.py``, configs/default.py)
trained on the simulator's receiver and vehicle mixture: ``params.msgpack`` (Flax
serialization) and ``model.json`` (the model config it was built from and the SHA-256 of
the weights, checked on load)::

    from jaxfuse import pretrained
    model, params = pretrained.load()          # the default model
    carry = filter.init_carry(model, initial_state)
    carry, out = filter.make_run(model)(params, carry, cycles)

:func:`export` writes the same two files from a training's best checkpoint.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import chex
import jax
import ml_collections
from flax import serialization

from jaxfuse import filter as jf
from jaxfuse import integrity, nets

DIRECTORY = Path(__file__).resolve().parent
_PARAMS, _MODEL = "params.msgpack", "model.json"


def export(model_config: ml_collections.ConfigDict, params: chex.ArrayTree,
           out_dir: str | Path, metadata: dict | None = None) -> Path:
    """Write ``params.msgpack`` and ``model.json`` into ``out_dir`` (atomically)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = serialization.to_bytes(jax.device_get(params))
    record = {"model_config": json.loads(json.dumps(model_config.to_dict())),
              "params_sha256": hashlib.sha256(data).hexdigest(), "metadata": metadata or {}}
    integrity.atomic_write(out_dir / _PARAMS, lambda f: f.write(data))
    text = json.dumps(record, indent=1).encode()
    integrity.atomic_write(out_dir / _MODEL, lambda f: f.write(text))
    return out_dir


def _folder(name_or_dir: str | Path) -> Path:
    folder = Path(name_or_dir)
    if not folder.is_dir():
        folder = DIRECTORY / str(name_or_dir)
    if not (folder / _MODEL).exists():
        raise FileNotFoundError(f"{folder / _MODEL}: no exported model")
    return folder


def model_config(name_or_dir: str | Path = "default") -> ml_collections.ConfigDict:
    """The model config the weights ``name`` (or exported into a directory) were built
    from (see :func:`load`)."""
    record = json.loads((_folder(name_or_dir) / _MODEL).read_text())
    return nets.with_added_fields(record["model_config"])


def metadata(name_or_dir: str | Path = "default") -> dict:
    """What :func:`export` was given as ``metadata`` with the weights ``name`` (or
    exported into a directory): where they were trained, and on what."""
    return json.loads((_folder(name_or_dir) / _MODEL).read_text())["metadata"]


def is_export(path: str | Path) -> bool:
    """Whether ``path`` names shipped weights or a folder :func:`export` wrote."""
    try:
        _folder(path)
    except FileNotFoundError:
        return False
    return True


def load(name_or_dir: str | Path = "default") -> tuple[nets.FusionModel, chex.ArrayTree]:
    """The model and parameters shipped as ``name`` (or exported into a directory).

    Raises:
      FileNotFoundError: nothing exported there.
      ValueError: the weights differ from the digest saved with them.
    """
    folder = _folder(name_or_dir)
    record = json.loads((folder / _MODEL).read_text())
    data = (folder / _PARAMS).read_bytes()
    if hashlib.sha256(data).hexdigest() != record["params_sha256"]:
        raise ValueError(f"{folder / _PARAMS}: damaged (its digest differs from model.json's)")
    model = nets.make_model(nets.with_added_fields(record["model_config"]))
    template = jf.init_params(model, jax.random.key(0))
    params = serialization.from_bytes(template, data)
    # from_bytes keeps the stored arrays whatever their shapes; weights exported by a
    # version whose networks read other inputs would fail later, in a matmul.
    for (path, want), got in zip(jax.tree_util.tree_flatten_with_path(template)[0],
                                 jax.tree.leaves(params), strict=True):
        if want.shape != got.shape:
            raise ValueError(
                f"{folder / _PARAMS}: {jax.tree_util.keystr(path)} has shape "
                f"{list(got.shape)}, this version of jaxfuse expects {list(want.shape)} "
                f"for its model config; the weights come from another version")
    return model, params
