"""Weights in and out: openpi / big_vision parameter trees, openpi checkpoint directories, our own format.

openpi names (what `from_openpi` reads and `to_openpi` writes), layers stacked on a leading axis:
`PaliGemma/img/...` (SigLIP), `PaliGemma/llm/embedder/input_embedding`,
`PaliGemma/llm/layers/{attn/q_einsum,attn/kv_einsum,attn/attn_vec_einsum}{,_1}/w`,
`PaliGemma/llm/layers/mlp{,_1}/{gating_einsum,linear}`, norms `pre_attention_norm`, `pre_ffw_norm`,
`final_norm` with `scale` or (π0.5 expert) `Dense_0/{kernel,bias}`; the action head's linear layers at the
top level. A `_1` suffix marks the expert stream. Trees may be nested dicts or '/'-flattened, may have a
leading `params/` and may carry nnx `value` leaves. Our own checkpoints are a JSON config plus the leaves
written by `eqx.tree_serialise_leaves` (no pickle).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from pi05.expert import Pi0ActionHead, Pi0HeadConfig, Pi05ActionHead, Pi05HeadConfig
from pi05.gemma import GemmaConfig, MixtureBlock
from pi05.nn import AdaRMSNorm
from pi05.siglip import EncoderBlock, SiglipConfig
from pi05.unstack import stack_layers
from pi05.vla import VLA, VLAConfig

Where = Callable[[VLA], Any]


def _linear(prefix: str, get: Callable[[VLA], Any]) -> list[tuple[str, Where]]:
    return [(f"{prefix}/kernel", lambda m: get(m).kernel), (f"{prefix}/bias", lambda m: get(m).bias)]


def _norm(prefix: str, get: Callable[[VLA], Any], adaptive: bool) -> list[tuple[str, Where]]:
    if adaptive:
        return _linear(f"{prefix}/Dense_0", lambda m: get(m).modulation)
    return [(f"{prefix}/scale", lambda m: get(m).scale)]


def _vblocks(m: VLA) -> EncoderBlock:
    """The stacked SigLIP blocks (openpi's layout; restack an unstacked model with `stack_layers`)."""
    assert not isinstance(m.vision.blocks, tuple), "weights: expected the stacked layout"
    return m.vision.blocks


def _lblocks(m: VLA) -> MixtureBlock:
    assert not isinstance(m.llm.blocks, tuple), "weights: expected the stacked layout"
    return m.llm.blocks


def name_map(model: VLA) -> list[tuple[str, Where]]:
    """(openpi path, accessor) for every parameter of `model`."""
    img, llm = "PaliGemma/img", "PaliGemma/llm"
    blk = f"{img}/Transformer/encoderblock"
    mha = f"{blk}/MultiHeadDotProductAttention_0"
    out: list[tuple[str, Where]] = [
        (f"{img}/embedding/kernel", lambda m: m.vision.patch_kernel),
        (f"{img}/embedding/bias", lambda m: m.vision.patch_bias),
        (f"{img}/pos_embedding", lambda m: m.vision.pos_embedding),
        (f"{blk}/LayerNorm_0/scale", lambda m: _vblocks(m).norm1.scale),
        (f"{blk}/LayerNorm_0/bias", lambda m: _vblocks(m).norm1.bias),
        (f"{blk}/LayerNorm_1/scale", lambda m: _vblocks(m).norm2.scale),
        (f"{blk}/LayerNorm_1/bias", lambda m: _vblocks(m).norm2.bias),
        *_linear(f"{blk}/MlpBlock_0/Dense_0", lambda m: _vblocks(m).mlp_in),
        *_linear(f"{blk}/MlpBlock_0/Dense_1", lambda m: _vblocks(m).mlp_out),
        (f"{img}/Transformer/encoder_norm/scale", lambda m: m.vision.encoder_norm.scale),
        (f"{img}/Transformer/encoder_norm/bias", lambda m: m.vision.encoder_norm.bias),
        *_linear(f"{img}/head", lambda m: m.vision.head),
        (f"{llm}/embedder/input_embedding", lambda m: m.llm.embedder.table),
    ]
    for proj in ("query", "key", "value"):
        out.append((f"{mha}/{proj}/kernel", lambda m, p=proj: getattr(_vblocks(m).attn, p)))
        out.append((f"{mha}/{proj}/bias", lambda m, p=proj: getattr(_vblocks(m).attn, f"{p}_bias")))
    out.append((f"{mha}/out/kernel", lambda m: _vblocks(m).attn.out))
    out.append((f"{mha}/out/bias", lambda m: _vblocks(m).attn.out_bias))
    for i, stream in enumerate(_lblocks(model).streams):
        sfx = "" if i == 0 else f"_{i}"
        adaptive = isinstance(stream.attn_norm, AdaRMSNorm)

        def s(m, i=i):
            return _lblocks(m).streams[i]

        lay = f"{llm}/layers"
        out += [
            (f"{lay}/attn/q_einsum{sfx}/w", lambda m, s=s: s(m).q),
            (f"{lay}/attn/kv_einsum{sfx}/w", lambda m, s=s: s(m).kv),
            (f"{lay}/attn/attn_vec_einsum{sfx}/w", lambda m, s=s: s(m).o),
            (f"{lay}/mlp{sfx}/gating_einsum", lambda m, s=s: s(m).mlp.gating),
            (f"{lay}/mlp{sfx}/linear", lambda m, s=s: s(m).mlp.linear),
            *_norm(f"{lay}/pre_attention_norm{sfx}", lambda m, s=s: s(m).attn_norm, adaptive),
            *_norm(f"{lay}/pre_ffw_norm{sfx}", lambda m, s=s: s(m).ffw_norm, adaptive),
            *_norm(f"{llm}/final_norm{sfx}", lambda m, i=i: m.llm.final_norms[i], adaptive),
        ]
    if isinstance(model.head, Pi05ActionHead | Pi0ActionHead):
        for f in dataclasses.fields(model.head) if dataclasses.is_dataclass(model.head) else ():
            out += _linear(f.name, lambda m, n=f.name: getattr(m.head, n))
    return out


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dict → '/'-joined keys (already-flat keys pass through)."""
    flat: dict[str, Any] = {}
    for k, v in tree.items():
        key = f"{prefix}/{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            flat.update(flatten(v, key))
        else:
            flat[key] = v
    return flat


def unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for k, v in flat.items():
        d = tree
        *path, leaf = k.split("/")
        for p in path:
            d = d.setdefault(p, {})
        d[leaf] = v
    return tree


def _normalise_keys(flat: dict[str, Any]) -> dict[str, Any]:
    if flat and all(k.endswith("/value") for k in flat):  # nnx.State pure dicts keep a `value` leaf
        flat = {k[: -len("/value")]: v for k, v in flat.items()}
    if flat and all(k.startswith("params/") for k in flat):
        flat = {k[len("params/") :]: v for k, v in flat.items()}
    return flat


def from_openpi(params: Mapping[str, Any], config: VLAConfig, *, dtype=None) -> VLA:
    """Build our model from an openpi / big_vision parameter tree (nested or '/'-flattened)."""
    flat = _normalise_keys(flatten(params))
    skeleton = eqx.filter_eval_shape(VLA, config, key=jax.random.key(0))
    mapping = name_map(skeleton)
    want = {name for name, _ in mapping}
    missing, unexpected = sorted(want - set(flat)), sorted(set(flat) - want)
    if missing or unexpected:
        raise ValueError(
            f"from_openpi: the tree does not match config {config.name!r}: "
            f"missing {missing[:8]}{'…' if len(missing) > 8 else ''} ({len(missing)}), "
            f"unexpected {unexpected[:8]}{'…' if len(unexpected) > 8 else ''} ({len(unexpected)})"
        )
    values = []
    for name, where in mapping:
        target = where(skeleton)
        arr = jnp.asarray(flat[name], dtype or target.dtype)
        if arr.shape != target.shape:
            raise ValueError(f"from_openpi: {name}: expected shape {target.shape}, got {arr.shape}")
        values.append(arr)
    wheres = [w for _, w in mapping]
    return eqx.tree_at(lambda m: [w(m) for w in wheres], skeleton, values)


def to_openpi(model: VLA, *, flat: bool = False) -> dict[str, Any]:
    """Our model → openpi's parameter tree (numpy arrays), nested unless `flat`."""
    model = stack_layers(model)  # openpi's layout is stacked; an unstacked inference model is restacked
    out = {name: np.asarray(where(model)) for name, where in name_map(model)}
    return out if flat else unflatten(out)


def load_openpi_checkpoint(path: str | Path, config: VLAConfig, *, dtype=None) -> VLA:
    """Load an openpi checkpoint directory (`<dir>/params`, written by orbax) into our model."""
    import orbax.checkpoint as ocp

    path = Path(path).resolve()
    params_dir = path / "params" if (path / "params").is_dir() else path
    if not params_dir.is_dir():
        raise FileNotFoundError(
            f"load_openpi_checkpoint: no directory {params_dir} (expected <checkpoint>/params)"
        )
    with ocp.PyTreeCheckpointer() as ckptr:
        tree = ckptr.restore(params_dir)
    if isinstance(tree, Mapping) and set(tree) == {"params"}:
        tree = tree["params"]
    return from_openpi(tree, config, dtype=dtype)


# --- our own format ----------------------------------------------------------------------------------

_CONFIG_TYPES = {c.__name__: c for c in (VLAConfig, SiglipConfig, GemmaConfig, Pi05HeadConfig, Pi0HeadConfig)}


def config_to_dict(cfg: Any) -> Any:
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        d = {f.name: config_to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
        return {"__type__": type(cfg).__name__, **d}
    if isinstance(cfg, tuple):
        return list(cfg)
    return cfg


def config_from_dict(d: Any) -> Any:
    if isinstance(d, dict) and "__type__" in d:
        cls = _CONFIG_TYPES.get(d["__type__"])
        if cls is None:
            raise ValueError(f"config: unknown type {d['__type__']!r}; known {sorted(_CONFIG_TYPES)}")
        kw = {k: config_from_dict(v) for k, v in d.items() if k != "__type__"}
        if "cameras" in kw:
            kw["cameras"] = tuple(kw["cameras"])
        return cls(**kw)
    return d


def save(path: str | Path, model: VLA) -> Path:
    """Write `config.json` and `model.eqx` into the directory `path` (always in the stacked layout)."""
    model = stack_layers(model)
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps(config_to_dict(model.config), indent=1))
    eqx.tree_serialise_leaves(path / "model.eqx", model)
    return path


def load(path: str | Path) -> VLA:
    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"pi05.weights.load: no config.json in {path}")
    cfg = config_from_dict(json.loads((path / "config.json").read_text()))
    skeleton = eqx.filter_eval_shape(VLA, cfg, key=jax.random.key(0))
    return eqx.tree_deserialise_leaves(path / "model.eqx", skeleton)
