"""How many scenes does the main job's small ViT need to find an item? A vision-only probe.

    python scripts/probe_vision.py --scenes 64 --palette random
    python scripts/probe_vision.py --scenes 1024 --palette fixed --width 64 --depth 2 --steps 1500
    python scripts/probe_vision.py --target named --scenes 1024 --palette fixed --width 64 --depth 2

Renders `--scenes` training scenes of `dishes_in_sink` (base camera, the tiny preset's 32 px) and 64
unseen ones (split `eval`), and trains a from-scratch SigLIP of the given size with an attention-pooled
linear head to regress the xy of the item nearest the robot (the one the scripted expert picks
first). It prints the mean error on the training scenes and on the unseen ones against predicting the
mean. Nothing of the VLA is involved: it isolates whether the pixels of that many scenes suffice.

`--target named` asks the language-following question instead: scenes of `language_following` (five
distinct items), one item per scene drawn at random, and the probe's attention query is a learnt
embedding of that item's colour + category (what the prompt names). It regresses the named item's xy;
the reference error is that of the nearest item's xy (a model that ignores the name and localises the
nearest item well), besides the mean.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from pi05.siglip import Siglip, SiglipConfig
from recipes import experiment


def scenes(preset, split: str, n: int, seed: int, target: str = "nearest", **task_overrides):
    """Base-camera images [n, s, s, 3] in [-1, 1], the target item's xy [n, 2], its (colour, category)
    [n, 2] and the nearest item's xy [n, 2]."""
    name = "dishes_in_sink" if target == "nearest" else "language_following"
    task = preset.make_task(name, split=split, **task_overrides)

    def one(k):
        s = task.reset(k)
        pos = task.item_pos(s)[:, :2]
        near = pos[jnp.argmin(jnp.linalg.norm(pos, axis=-1))]
        if target == "nearest":
            i = jnp.argmin(jnp.linalg.norm(pos, axis=-1))
        else:
            i = jax.random.randint(jax.random.fold_in(k, 99), (), 0, pos.shape[0])
        name = jnp.stack([s.layout.item_colour[i], s.layout.item_category[i]])
        return task.images(s)[task.robot.base_camera], pos[i], name, near

    return jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(seed), n))


class Probe(eqx.Module):
    vision: Siglip
    query: jax.Array
    colour: jax.Array  # [colours, dim] name embeddings (named target only)
    category: jax.Array
    head: eqx.nn.Linear
    early: bool = eqx.field(static=True)

    def __init__(self, cfg: SiglipConfig, *, key, early: bool = False):
        from embodiments.sim import scene

        k1, k2, k3, k4, k5 = jax.random.split(key, 5)
        self.vision = Siglip(cfg, 64, key=k1)
        self.query = jax.random.normal(k3, (64,)) * 0.1
        dim = cfg.width if early else 64  # early: added to every patch token; else to the query
        self.colour = jax.random.normal(k4, (len(scene.COLOURS), dim)) * 0.1
        self.category = jax.random.normal(k5, (len(scene.CATEGORIES), dim)) * 0.1
        self.head = eqx.nn.Linear(64, 2, key=k2)
        self.early = early

    def features(self, x, name):
        """Early fusion: the name embedding joins every patch token before the encoder blocks, so
        self-attention can compare each patch with the name (`Siglip.encode` with one addition)."""
        v = self.vision
        t = v.stem(x)
        b, gh, gw, w = t.shape
        t = (
            t.reshape(b, gh * gw, w)
            + v.pos_embedding
            + (self.colour[name[:, 0]] + self.category[name[:, 1]])[:, None]
        )
        dynamic, static = eqx.partition(v.blocks, eqx.is_array)
        t, _ = jax.lax.scan(lambda h, prm: (eqx.combine(prm, static)(h), None), t, dynamic)
        return v.head(v.encoder_norm(t))

    def __call__(self, x, name=None):
        if self.early and name is not None:
            t, q = self.features(x, name), self.query
        else:
            t = self.vision(x)  # [b, patches, 64]
            q = (
                self.query
                if name is None
                else self.query + self.colour[name[:, 0]] + self.category[name[:, 1]]
            )
        a = jax.nn.softmax(jnp.einsum("bpd,...d->bp", t, q), -1)
        return jax.vmap(self.head)((a[..., None] * t).sum(1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=64)
    ap.add_argument("--palette", default="random", choices=["random", "fixed"])
    ap.add_argument("--patch", type=int, default=8)
    ap.add_argument("--image-size", type=int, default=32)
    ap.add_argument("--width", type=int, default=32)
    ap.add_argument("--depth", type=int, default=1)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--target", default="nearest", choices=["nearest", "named"])
    ap.add_argument("--early", action="store_true", help="named: fuse the name into the patch tokens")
    ap.add_argument(
        "--distinct-colours", action="store_true", help="named: every item of a scene a different colour"
    )
    args = ap.parse_args()
    named = args.target == "named"
    p = dataclasses.replace(experiment.PRESETS["tiny"], image_size=args.image_size, palette=args.palette)
    t0 = time.time()
    over = {"distinct_colours": True} if args.distinct_colours else {}
    x, y, nm, _ = scenes(p, "train", args.scenes, 0, args.target, **over)
    xe, ye, nme, near_e = scenes(p, "eval", 64, 1, args.target, **over)
    print(f"rendered {args.scenes} + 64 scenes in {time.time() - t0:.0f} s")
    mu, sd = y.mean(0), y.std(0)
    cfg = SiglipConfig(
        width=args.width, depth=args.depth, mlp_dim=4 * args.width, num_heads=max(1, args.width // 32),
        patch_size=args.patch, image_size=args.image_size,
    )  # fmt: skip
    net = Probe(cfg, key=jax.random.key(0), early=args.early)
    opt = optax.adamw(1e-3, weight_decay=1e-4)
    state = opt.init(eqx.filter(net, eqx.is_array))

    @eqx.filter_jit
    def step(net, state, xb, nb, yb):
        loss, g = eqx.filter_value_and_grad(lambda m: jnp.mean((m(xb, nb if named else None) - yb) ** 2))(net)
        u, state = opt.update(g, state, eqx.filter(net, eqx.is_array))
        return eqx.apply_updates(net, u), state, loss

    def cm(net, xs, ns, ys) -> float:
        return float(jnp.mean(jnp.linalg.norm(net(xs, ns if named else None) * sd + mu - ys, axis=-1)) * 100)

    print(f"predicting the mean: {float(jnp.mean(jnp.linalg.norm(mu - ye, axis=-1)) * 100):.1f} cm on unseen")
    if named:
        print(f"the nearest item's xy: {float(jnp.mean(jnp.linalg.norm(near_e - ye, axis=-1)) * 100):.1f} cm")
    rng = np.random.default_rng(0)
    for i in range(args.steps + 1):
        idx = rng.integers(0, args.scenes, 32)
        net, state, loss = step(net, state, x[idx], nm[idx], (y[idx] - mu) / sd)
        if i % max(1, args.steps // 5) == 0:
            print(f"step {i:5d}  loss {float(loss):.3f}  train {cm(net, x[:64], nm[:64], y[:64]):.1f} cm  "
                  f"unseen {cm(net, xe, nme, ye):.1f} cm", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
