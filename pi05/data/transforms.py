"""Composable per-example transforms: ``f(example, rng) -> example``.

The usual robot pipeline, in order::

    Compose([Normalize(stats), Cameras(model_cameras, size=224), PadTo(state_dim=32, action_dim=32),
             Tokenize(layout, max_len=200, fast=fast_tokenizer), ToModel()])

followed, on whole batches in JAX, by ``pi05.data.augment.ImagePipeline`` (crop / rotate / jitter and
the uint8 -> [-1, 1] conversion). Examples without actions (``HL``, ``WD``) get zero actions and
``flow_mask`` False, so every batch has one shape and the flow loss ignores them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from pi05.data.episodes import DataError
from pi05.data.normalize import MIN_RANGE, quantile_bounds
from pi05.data.normalize import compute_stats as _stats
from pi05.data.sources import Kind

Example = dict[str, Any]


class Compose:
    def __init__(self, transforms: Sequence[Callable[[Example, np.random.Generator], Example]]):
        self.transforms = list(transforms)

    def __call__(self, ex: Example, rng: np.random.Generator) -> Example:
        for t in self.transforms:
            ex = t(ex, rng)
        return ex


# -- normalisation ---------------------------------------------------------------------------------


def quantile_normalize(
    x: np.ndarray, q01: np.ndarray, q99: np.ndarray, min_range: float = MIN_RANGE
) -> np.ndarray:
    """Map [q01, q99] to [-1, 1] (float32), through ``pi05.data.normalize.quantile_bounds``: a dim whose
    range is under ``min_range`` is divided by ``min_range / 2``, not by ~0 (openpi issue 814)."""
    mid, half = quantile_bounds(q01, q99, min_range)
    return ((np.asarray(x, np.float64) - mid) / half).astype(np.float32)


def quantile_unnormalize(
    y: np.ndarray, q01: np.ndarray, q99: np.ndarray, min_range: float = MIN_RANGE
) -> np.ndarray:
    mid, half = quantile_bounds(q01, q99, min_range)
    return (np.asarray(y, np.float64) * half + mid).astype(np.float32)


def compute_stats(arrays: Sequence[np.ndarray]) -> dict[str, list[float]]:
    """mean / std / q01 / q99 per dimension over the ``[T, D]`` arrays, as JSON-ready lists (and the
    row count); ``pi05.data.normalize.compute_stats`` does the work (exact up to 100 000 rows)."""
    arrays = [np.asarray(a, np.float64) for a in arrays]
    if sum(a.shape[0] for a in arrays) == 0:
        raise DataError("compute_stats", "no samples")
    return _stats(arrays).to_json()


@dataclasses.dataclass(frozen=True)
class Normalize:
    """Per-dataset quantile normalisation of ``state`` and ``actions``.

    ``stats[key]["state" | "actions"]`` holds ``q01`` / ``q99`` (a JSON dict, or a
    ``pi05.data.normalize.Stats`` as ``embodiments.normalize.load_stats`` returns), or an object with
    ``apply(x)``. ``key`` is the example's ``source``
    name, falling back to its ``embodiment``.
    """

    stats: Mapping[str, Mapping[str, Any]]

    def __call__(self, ex: Example, rng: np.random.Generator) -> Example:
        if ex.get("actions") is None and ex.get("state") is None:
            return ex
        key = ex.get("source") if ex.get("source") in self.stats else ex.get("embodiment")
        if key not in self.stats:
            raise DataError(
                ex.get("where", "?"),
                f"no normalisation stats for {ex.get('source')!r} / "
                f"{ex.get('embodiment')!r}; have {sorted(self.stats)}",
            )
        out = dict(ex)
        for field in ("state", "actions"):
            if ex.get(field) is None:
                continue
            st = self.stats[key][field]
            if hasattr(st, "apply"):
                out[field] = np.asarray(st.apply(ex[field]), np.float32)
                continue
            get = st.get if isinstance(st, Mapping) else lambda k, st=st: getattr(st, k)
            q01, q99 = np.asarray(get("q01"), np.float32), np.asarray(get("q99"), np.float32)
            if q01.shape[-1] != np.shape(ex[field])[-1]:
                raise DataError(
                    ex.get("where", "?"),
                    f"{field} dim {np.shape(ex[field])[-1]} does not match "
                    f"the stats of {key!r} ({q01.shape[-1]})",
                )
            out[field] = quantile_normalize(np.asarray(ex[field], np.float32), q01, q99)
        return out


# -- cameras and images ----------------------------------------------------------------------------


def resize_uint8(img: np.ndarray, size: int) -> np.ndarray:
    """Resize with padding to a square ``size`` (aspect kept, like openpi's resize_with_pad)."""
    from PIL import Image

    h, w = img.shape[:2]
    if (h, w) == (size, size):
        return img
    s = size / max(h, w)
    nh, nw = max(1, round(h * s)), max(1, round(w * s))
    small = np.asarray(Image.fromarray(img).resize((nw, nh), Image.Resampling.BILINEAR))
    out = np.zeros((size, size, 3), np.uint8)
    top, left = (size - nh) // 2, (size - nw) // 2
    out[top : top + nh, left : left + nw] = small
    return out


@dataclasses.dataclass(frozen=True)
class Cameras:
    """Map the example's cameras onto the model's camera slots, resized; absent slots get a black
    image and mask False. ``rename[embodiment][dataset camera] = model camera``; ``required`` cameras
    must be present (a missing one is bad data, not an absent slot)."""

    names: Sequence[str]
    size: int
    rename: Mapping[str, Mapping[str, str]] = dataclasses.field(default_factory=dict)
    required: Sequence[str] = ()

    def __call__(self, ex: Example, rng: np.random.Generator) -> Example:
        mapping = self.rename.get(ex.get("embodiment") or "", {})
        imgs = {mapping.get(k, k): v for k, v in ex["images"].items()}
        unknown = sorted(set(imgs) - set(self.names))
        if unknown:
            raise DataError(
                ex.get("where", "?"), f"cameras {unknown} have no model slot; slots {list(self.names)}"
            )
        for cam in self.required:
            if cam not in imgs:
                raise DataError(ex.get("where", "?"), f"missing required camera {cam!r}; has {sorted(imgs)}")
        if not imgs:
            raise DataError(ex.get("where", "?"), "example has no camera image at all")
        out = dict(ex)
        out["images"] = {
            c: resize_uint8(imgs[c], self.size) if c in imgs else np.zeros((self.size,) * 2 + (3,), np.uint8)
            for c in self.names
        }
        out["image_masks"] = {c: np.bool_(c in imgs) for c in self.names}
        return out


# -- padding -------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PadTo:
    """Zero-pad ``state`` / ``actions`` to the model's dimensions, with masks of the real dimensions."""

    state_dim: int
    action_dim: int
    horizon: int

    def __call__(self, ex: Example, rng: np.random.Generator) -> Example:
        out = dict(ex)
        w = ex.get("where", "?")
        state = ex.get("state")
        state = np.zeros((0,), np.float32) if state is None else np.asarray(state, np.float32)
        if state.shape[-1] > self.state_dim:
            raise DataError(w, f"state dim {state.shape[-1]} exceeds the model's {self.state_dim}")
        out["state"] = np.pad(state, (0, self.state_dim - state.shape[-1]))
        out["state_mask"] = np.arange(self.state_dim) < state.shape[-1]
        acts = ex.get("actions")
        if acts is None:
            out["actions"] = np.zeros((self.horizon, self.action_dim), np.float32)
            out["action_mask"] = np.zeros((self.action_dim,), bool)
            out["action_is_real"] = np.zeros((self.horizon,), bool)
            return out
        acts = np.asarray(acts, np.float32)
        if acts.shape[0] != self.horizon:
            raise DataError(
                w, f"action chunk has {acts.shape[0]} steps, the model's horizon is {self.horizon}"
            )
        if acts.shape[-1] > self.action_dim:
            raise DataError(w, f"action dim {acts.shape[-1]} exceeds the model's {self.action_dim}")
        out["actions"] = np.pad(acts, ((0, 0), (0, self.action_dim - acts.shape[-1])))
        out["action_mask"] = np.arange(self.action_dim) < acts.shape[-1]
        return out


# -- tokens ----------------------------------------------------------------------------------------


def check_state_dims(dims, field: str) -> None:
    """`dims` is None or a non-empty tuple of distinct integers (indices, negative from the end)."""
    if dims is None:
        return
    ok = (
        isinstance(dims, tuple) and dims and all(isinstance(i, int) and not isinstance(i, bool) for i in dims)
    )
    if not ok or len(set(dims)) != len(dims):
        raise ValueError(f"{field}: expected None or a non-empty tuple of distinct integers, got {dims!r}")


def select_state_dims(state: np.ndarray, dims: tuple[int, ...]) -> np.ndarray:
    """`state[..., dims]` (the real dims a prompt shows), with a clear error when one is out of range."""
    n = state.shape[-1]
    bad = [i for i in dims if not -n <= i < n]
    if bad:
        raise ValueError(f"indices {bad} are out of range for a state of {n} dims")
    return np.asarray(state)[..., list(dims)]


@dataclasses.dataclass(frozen=True)
class Tokenize:
    """Tokens through ``pi05.prompt.PromptLayout``, by kind of example:

    - robot kinds (MM / ME / CE / VI): ``layout.action`` with the control mode, the 256-bin state
      (``state_in_prompt``; π0 takes state only as a vector) and FAST targets of the chunk's real
      dimensions when ``fast`` is given (π0.5 pre-training, π0-FAST, the hybrid);
    - HL: ``layout.subtask`` (target: the current subtask label);
    - WD: ``layout.vqa`` (prompt: question or caption request, target: answer / caption).

    Also sets ``token_expert_mask``: the prefix only, so the flow expert never attends to FAST targets.

    ``state_dropout``: the probability that a robot or HL example's prompt leaves its state out (drawn
    per example from the loader's rng; training only). A model that always sees its state can predict
    most of a demonstration by continuing the motion the state shows, and then never learns to find the
    items in the images (`scripts/probe_image.py`); without the state it must look.

    ``state_dims``: which of the example's real state dims (those of ``state_mask``, in order) the prompt
    shows; None shows all. ``(-1,)`` keeps the last one, the gripper in every simulated robot's state
    (`embodiments.sim`): whether the hand holds something, without the arm's position to extrapolate.
    """

    layout: Any
    fast: Any = None
    state_in_prompt: bool = True
    control_in_prompt: bool = True
    state_dropout: float = 0.0
    state_dims: tuple[int, ...] | None = None

    def __post_init__(self):
        if not 0.0 <= self.state_dropout < 1.0:
            raise ValueError(f"Tokenize.state_dropout: expected in [0, 1), got {self.state_dropout!r}")
        check_state_dims(self.state_dims, "Tokenize.state_dims")

    def __call__(self, ex: Example, rng: np.random.Generator) -> Example:
        kind = Kind(ex.get("kind", "ME"))
        where = ex.get("where", "?")
        mask = ex.get("state_mask")
        state = None
        has_state = ex.get("embodiment") is not None and mask is not None and mask.any()
        dropped = bool(self.state_dropout) and rng.random() < self.state_dropout
        if self.state_in_prompt and has_state and not dropped:
            state = np.asarray(ex["state"])[mask]
            if self.state_dims is not None:
                try:
                    state = select_state_dims(state, self.state_dims)
                except ValueError as err:
                    raise DataError(where, f"Tokenize.state_dims: {err}") from err
        try:
            if kind == Kind.WD:
                toks = self.layout.vqa(ex["prompt"], ex["target"])
            elif kind == Kind.HL:
                toks = self.layout.subtask(ex["prompt"], subtask=ex["target"], state=state)
            else:
                fast_ids = None
                if self.fast is not None:
                    real = np.asarray(ex["action_mask"])
                    fast_ids = self.fast.encode(np.asarray(ex["actions"])[None][..., real])[0]
                mode = ex.get("control_mode") if self.control_in_prompt else None
                toks = self.layout.action(ex["prompt"], state=state, control_mode=mode, fast_ids=fast_ids)
        except DataError:
            raise
        except ValueError as err:
            raise DataError(where, f"tokenize ({kind}): {err}") from err
        out = dict(ex)
        out.update(toks.asdict())
        out["token_expert_mask"] = out["token_mask"] & ~out["token_ar_mask"]
        return out


@dataclasses.dataclass(frozen=True)
class ToModel:
    """Keep only the arrays the train step needs: images (uint8 until augmentation), masks, state,
    tokens and masks, actions, and ``flow_mask`` (whether this example trains the flow loss)."""

    def __call__(self, ex: Example, rng: np.random.Generator) -> Example:
        kind = Kind(ex.get("kind", "ME"))
        keys = (
            "images",
            "image_masks",
            "state",
            "tokens",
            "token_mask",
            "token_ar_mask",
            "token_loss_mask",
            "token_expert_mask",
            "actions",
            "action_mask",
        )
        out = {k: ex[k] for k in keys if k in ex}
        missing = [k for k in keys if k not in ex]
        if missing:
            raise DataError(
                ex.get("where", "?"), f"ToModel: example lacks {missing} (a transform is missing)"
            )
        out["flow_mask"] = np.bool_(kind.has_actions and ex.get("embodiment") is not None)
        for k in ("where", "source", "kind"):
            if k in ex:
                out[k] = ex[k]
        if not np.all(np.isfinite(out["actions"])) or not np.all(np.isfinite(out["state"])):
            raise DataError(ex.get("where", "?"), "non-finite state / actions after the transforms")
        return out
