"""Stages 1 and 2 of the main job: demonstrations, scene-made web data, FAST and normalisation stats.

Stage 1 (`generate`) runs the scripted experts of each preset task (`embodiments.sim.demos`) and writes,
under ``RUN/data/``, one episode directory per source in the ``pi05-episodes`` format:

- the demos themselves as their kind's robot data (``ME`` / ``CE`` for the static Panda, ``MM`` for the
  mobile TIAGo), with per-step subtask labels from the expert (the ``HL`` source reads the same
  episodes with the subtask as text target);
- ``VI`` episodes: each demo cut where its subtask changes, the segment's prompt being the step-level
  command ("pick up the red bowl"), as a person would say it;
- ``WD`` items made from the first frame of every demo's base camera: a caption, VQA about colours /
  counts / left-right positions, and object boxes (projected through the camera) as location tokens.

Stage 2 (`fit_tokenizers`) computes per-embodiment normalisation stats (1 % / 99 % quantiles) of the
state and of the *chunk-relative* actions, and fits FAST on the normalised chunks.

Departure from the sim's action layout: arm / torso joint targets are trained relative to the state
at the chunk's first step (openpi's ``DeltaActions``): the targets differ from the current joints by a
few hundredths of a radian, which absolute normalisation would bury. Base velocities and the gripper
stay absolute. `ChunkRelative` applies it to training frames and `to_absolute` undoes it at rollout.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pi05.data import EpisodeDir, RobotDataset, Source, TextImageDataset, write_episodes
from pi05.data.episodes import CachedEpisodes, Episode, EpisodeCache, chunk_actions

ROBOT_KINDS = ("ME", "CE", "MM")


# -- chunk-relative actions ---------------------------------------------------------------------------


def relative_dims(action_dim: int, holonomic: bool, control: str = "joint") -> np.ndarray:
    """Mask of the action dims that are joint targets (relative to the state): not base, not gripper;
    none under end-effector control (see `recipes.experiment_control.relative_dims`)."""
    from recipes import experiment_control

    return experiment_control.relative_dims(action_dim, holonomic, control)


def info_relative_dims(info: dict) -> np.ndarray:
    """`relative_dims` of a task entry of the data meta (entries without "control" are joint)."""
    return relative_dims(info["action_dim"], info["holonomic"], info.get("control", "joint"))


def to_absolute(chunk: np.ndarray, state: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """Undo `ChunkRelative`: add the current state to the joint dims of a ``[B, H, A]`` chunk."""
    out = np.array(chunk, np.float32, copy=True)
    out[..., rel] += np.asarray(state, np.float32)[:, None, rel]
    return out


class ChunkRelative:
    """A robot dataset whose action chunks are relative to the frame's state on the ``rel`` dims."""

    def __init__(self, inner: RobotDataset, rel: np.ndarray):
        self.inner, self.rel = inner, np.asarray(rel, bool)

    def describe(self) -> str:
        return self.inner.describe() + " (chunk-relative joints)"

    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        ex = self.inner.sample(rng)
        acts = np.array(ex["actions"], np.float32, copy=True)
        acts[:, self.rel] -= np.asarray(ex["state"], np.float32)[self.rel]
        return {**ex, "actions": acts}


def relative_chunks(ep: Episode, horizon: int, rel: np.ndarray) -> np.ndarray:
    """Every chunk of an episode, relative as in training: ``[T, horizon, A]``."""
    chunks = np.stack([chunk_actions(ep.actions, t, horizon)[0] for t in range(ep.length)])
    chunks[..., rel] -= ep.state[:, None, rel]
    return chunks


# -- web data from the scenes -------------------------------------------------------------------------


def project_boxes(task, layout, qpos: np.ndarray, size: int) -> np.ndarray:
    """Image boxes (y0, x0, y1, x1) in [0, 1] of every item seen by the base camera at ``qpos``; NaN rows
    for items outside the image."""
    import mujoco

    m = task.mj_model
    keep = (m.body_pos.copy(), m.geom_size.copy(), m.geom_rgba.copy())
    try:
        m.body_pos[:], m.geom_size[:] = np.asarray(layout.body_pos), np.asarray(layout.geom_size)
        d = mujoco.MjData(m)
        d.qpos[:] = qpos
        mujoco.mj_forward(m, d)
        cam = task.cams[task.robot.base_camera]
        pos, rot = d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3)
        t = np.tan(np.deg2rad(m.cam_fovy[cam]) / 2)
        boxes = np.full((task.n_items, 4), np.nan)
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        for i, g in enumerate(task.item_geom):
            corners = d.geom_xpos[g] + (signs * m.geom_size[g]) @ d.geom_xmat[g].reshape(3, 3).T
            c = (corners - pos) @ rot  # camera frame: x right, y up, looking along -z
            if np.any(c[:, 2] >= -1e-3):
                continue
            u = (c[:, 0] / -c[:, 2] / t + 1) / 2
            v = (1 - c[:, 1] / -c[:, 2] / t) / 2
            box = np.clip([v.min(), u.min(), v.max(), u.max()], 0.0, 1.0)
            if (box[2] - box[0]) * (box[3] - box[1]) * size * size >= 1.0:  # at least a pixel
                boxes[i] = box
        return boxes
    finally:
        m.body_pos[:], m.geom_size[:], m.geom_rgba[:] = keep


_NUMBERS = ("zero", "one", "two", "three", "four", "five", "six")


def web_items(
    image: np.ndarray,
    names: Sequence[str],
    boxes: np.ndarray,
    where: str,
    places: Sequence[str] | None = None,
) -> list[dict]:
    """Caption, VQA (colour, count, left / right) and detection items for one scene image; with
    `places` (each item's counter slot in words, `experts.where_words`), also "where is the red cup?"
    -> "back left" for every visible item whose name is unique in the scene."""
    seen = [(n, b) for n, b in zip(names, boxes, strict=True) if np.isfinite(b).all()]
    img = {"base_0_rgb": image}
    out = []

    def add(prompt: str, target: str, **extra):
        out.append({"images": img, "prompt": prompt, "target": target, "where": where, **extra})

    if not seen:
        add("caption en", "an empty scene")
        return out
    add("caption en", " and ".join(f"a {n}" for n, _ in seen))
    add("how many items are there?", _NUMBERS[min(len(seen), len(_NUMBERS) - 1)])
    cats = [n.split(" ", 1)[1] for n, _ in seen]
    for (n, _), cat in zip(seen, cats, strict=True):
        if cats.count(cat) == 1:
            add(f"what colour is the {cat}?", n.split(" ", 1)[0])
    if len(seen) > 1:
        left = min(seen, key=lambda nb: nb[1][1] + nb[1][3])[0]
        add("which item is on the left?", left)
    if places is not None:
        for n, b, place in zip(names, boxes, places, strict=True):
            if np.isfinite(b).all() and list(names).count(n) == 1:
                add(f"where is the {n}?", place)
    add("detect", "", names=[n for n, _ in seen], boxes=np.stack([b for _, b in seen]))
    return out


# -- stage 1 ------------------------------------------------------------------------------------------


def _segments(subtasks: Sequence[str]) -> list[tuple[int, int, str]]:
    out, start = [], 0
    for t in range(1, len(subtasks) + 1):
        if t == len(subtasks) or subtasks[t] != subtasks[start]:
            if subtasks[start] != "done" and t - start >= 2:
                out.append((start, t, subtasks[start]))
            start = t
    return out


def trim_done(ep: Episode, keep: int) -> Episode:
    """Cut the idle tail: the expert holds still once the task is done, which would otherwise be a
    large share of the frames (and teach the high level to say "done" early). Keeps `keep` steps."""
    labels = list(ep.subtasks or [])
    end = len(labels)
    while end > 0 and labels[end - 1] == "done":
        end -= 1
    end = min(len(labels), end + keep)
    if end == len(labels) or end == 0:
        return ep
    return dataclasses.replace(
        ep,
        images={k: v[:end] for k, v in ep.images.items()},
        state=ep.state[:end],
        actions=ep.actions[:end],
        subtasks=labels[:end],
    )


def generate(preset, data_dir: Path, *, progress: bool = True) -> dict:
    """Stage 1: demos per task (resumable per task), VI segments and WD items. Returns the data meta."""
    from tqdm.auto import tqdm

    from embodiments.sim import household
    from recipes import experiment_control

    data_dir.mkdir(parents=True, exist_ok=True)
    meta_path = data_dir / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {"tasks": {}}
    bar = tqdm(preset.tasks, desc="demos", disable=not progress, dynamic_ncols=True)
    for task_name, kind in bar:
        bar.set_postfix(task=task_name)
        if task_name in meta["tasks"]:
            continue
        control = preset.control_for(kind)
        task = preset.make_task(task_name)
        seed = preset.seed * 1000 + household.names().index(task_name)
        n = preset.demos_for(task_name)
        repeats = preset.target_repeats.get(task_name, 1)
        noise = preset.demo_noise.get(task_name, 0.0)
        eps, initial = experiment_control.generate_demos(
            task, n, seed=seed, target_repeats=repeats, noise=noise
        )
        episodes, vi, web = _record(task, eps, initial, preset, task_name)
        n_open = preset.openings.get(task_name, 0)
        if n_open:
            # Different seed, so different scenes; long enough for a full chunk at each kept frame.
            horizon = preset.opening_steps_for(task_name) + preset.action_horizon
            t_open = preset.make_task(task_name, horizon=horizon)
            o_eps, o_init = experiment_control.generate_demos(
                t_open, n_open, seed=seed + 500, target_repeats=repeats, noise=noise
            )
            openings, _, o_web = _record(t_open, o_eps, o_init, preset, f"{task_name}-open", full=False)
            write_episodes(data_dir / f"{kind}-{task_name}-open", openings)
            web += o_web
        n_wd = preset.wd_scenes.get(task_name, 0)
        if n_wd:
            where = f"{task_name}-wd"
            web += scene_web_items(task, n_wd, seed=seed + 700, size=preset.image_size, where=where)
        write_episodes(data_dir / f"{kind}-{task_name}", episodes)
        write_episodes(data_dir / f"VI-{task_name}", vi)
        _save_web(data_dir / f"WD-{task_name}.npz", web)
        success = float(np.mean([d["success"] for d in eps]))
        meta["tasks"][task_name] = {
            "kind": kind,
            "embodiment": task.robot.name,
            "action_dim": task.action_dim,
            "holonomic": bool(task.robot.holonomic_base),
            "control": control,
            "episodes": len(episodes),
            "frames": int(sum(e.length for e in episodes)),
            "vi_segments": len(vi),
            "web_items": len(web),
            "openings": n_open,
            "opening_frames": int(sum(e.length for e in openings)) if n_open else 0,
            "wd_scenes": n_wd,
            "expert_success": success,
        }
        meta_path.write_text(json.dumps(meta, indent=1))
    return meta


def _record(task, eps: list[dict], initial, preset, where: str, *, full: bool = True):
    """Episodes, VI segments and WD items of one batch of expert rollouts. `full=False` (openings,
    cut mid-task): no done tail to trim and no VI segments."""

    layout, qpos0 = initial.layout, np.asarray(initial.data.qpos)
    episodes, vi, web = [], [], []
    from recipes import experiment_control

    mode = experiment_control.EPISODE_CONTROL_MODE[experiment_control.control_of(task)]  # metadata only
    for i, d in enumerate(eps):
        ep = Episode.from_dict({**d, "control_mode": mode}, where=f"{where}[{i}]")
        ep = trim_done(ep, keep=preset.keep_done) if full else ep
        episodes.append(ep)
        for a, b, text in _segments(ep.subtasks or []) if full else ():
            vi.append(
                dataclasses.replace(
                    ep,
                    images={k: v[a:b] for k, v in ep.images.items()},
                    state=ep.state[a:b],
                    actions=ep.actions[a:b],
                    prompt=text,
                    subtasks=list(ep.subtasks[a:b]),  # type: ignore[index]
                )
            )
        image = ep.images[task.robot.base_camera][0]
        web += _scene_items(task, layout, i, qpos0[i], image, preset.image_size, f"{where}[{i}]")
    return episodes, vi, web


def _scene_items(task, layout, i: int, qpos: np.ndarray, image: np.ndarray, size: int, where: str):
    """`web_items` of scene i of a batched layout: its item names and their boxes from `qpos`."""
    import jax

    lay = jax.tree.map(lambda x: x[i], layout)
    names = [task.describe(c, k) for c, k in zip(lay.item_category, lay.item_colour, strict=True)]
    places = None
    if task.config.subtask_where:
        from embodiments.sim.experts import where_words

        places = [where_words(qpos[a : a + 2]) for a in task.item_qadr]
    return web_items(image, names, project_boxes(task, lay, qpos, size), where, places)


def scene_web_items(task, n: int, *, seed: int, size: int, where: str, batch: int = 256) -> list[dict]:
    """WD items of `n` fresh training scenes of `task`, each rendered once at reset (no rollout): the
    base camera's first frame as the demos record it (uint8), item names and projected boxes."""
    import jax

    cam = task.robot.base_camera

    @jax.jit
    def reset(keys):
        s = jax.vmap(task.reset)(keys)
        return s, jax.vmap(lambda st: task.images(st)[cam])(s)

    out: list[dict] = []
    keys = jax.random.split(jax.random.key(seed), n)
    for start in range(0, n, batch):
        k = keys[start : start + batch]
        if k.shape[0] < batch:  # one compiled shape: pad the last batch, drop the extra scenes
            k = jax.numpy.concatenate([k, keys[: batch - k.shape[0]]])
        states, images = reset(k)
        images = ((np.asarray(images) + 1.0) * 127.5).round().astype(np.uint8)
        qpos = np.asarray(states.data.qpos)
        for i in range(min(batch, n - start)):
            out += _scene_items(task, states.layout, i, qpos[i], images[i], size, f"{where}[{start + i}]")
    return out


def _save_web(path: Path, items: list[dict]) -> None:
    arrays: dict[str, Any] = {"images": np.stack([it["images"]["base_0_rgb"] for it in items])}
    rows = [
        {
            "prompt": it["prompt"],
            "target": it["target"],
            "where": it["where"],
            "names": it.get("names"),
            "boxes": None if it.get("boxes") is None else np.asarray(it["boxes"]).tolist(),
        }
        for it in items
    ]
    arrays["rows"] = np.asarray(json.dumps(rows))
    np.savez_compressed(path, **arrays)


def load_web(path: Path) -> list[dict]:
    with np.load(path) as z:
        images, rows = z["images"], json.loads(str(z["rows"]))
    out = []
    for img, r in zip(images, rows, strict=True):
        it = {
            "images": {"base_0_rgb": img},
            "prompt": r["prompt"],
            "target": r["target"],
            "where": r["where"],
        }
        if r["boxes"] is not None:
            it.update(names=r["names"], boxes=np.asarray(r["boxes"], np.float64))
        out.append(it)
    return out


# -- sources and stage 2 ------------------------------------------------------------------------------


def source_task(source: str | None) -> str | None:
    """The task of a source name as `sources` writes it ("ME-dishes_in_sink-open" -> "dishes_in_sink")."""
    parts = (source or "").split("-")
    return parts[1] if len(parts) > 1 else None


def sources(
    data_dir: Path,
    meta: dict,
    *,
    horizon: int,
    kinds: Sequence[str],
    weights: dict[str, float],
    opening_share: float = 0.5,
    task_weights: dict[str, float] | None = None,
    episode_cache: EpisodeCache | None = None,
) -> list[Source]:
    """The mixture's sources for the kinds a stage trains on (one per task and kind; a task's episode
    openings, if any, are one more robot and HL source at `opening_share` of the demos' weight).
    `task_weights` multiplies the weights of a task's robot, HL and VI sources (default 1; WD keeps its
    share)."""
    out: list[Source] = []
    for task_name, info in meta["tasks"].items():
        rel = info_relative_dims(info)
        kind = info["kind"]
        tw = (task_weights or {}).get(task_name, 1.0)

        def robot(d, target=None, name="", lengths=None, rel=rel):
            if episode_cache is not None:
                # Loaded episodes stay in the run's shared cache (within its byte budget): the source's
                # own cache of 64 episodes alone re-read an episode file (~3 ms) for most examples of
                # the small preset's 3 072 robot episodes.
                d = CachedEpisodes(d, episode_cache)
            ds = RobotDataset(d, horizon=horizon, name=name, target=target, lengths=lengths)
            return ChunkRelative(ds, rel)

        dirs = [(EpisodeDir(data_dir / f"{kind}-{task_name}"), "", 1.0, None)]
        if info.get("openings"):
            o = EpisodeDir(data_dir / f"{kind}-{task_name}-open")
            # Openings stop mid-task: keep only frames whose whole action chunk was recorded.
            dirs.append((o, "-open", opening_share, np.maximum(o.lengths - horizon, 1)))
        for d, tag, share, lengths in dirs:
            if kind in kinds:
                out.append(
                    Source(
                        kind=kind,
                        name=f"{kind}-{task_name}{tag}",
                        weight=weights[kind] * share * tw,
                        dataset=robot(d, name=f"{kind}-{task_name}{tag}", lengths=lengths),
                    )
                )
            if "HL" in kinds:
                out.append(
                    Source(
                        kind="HL",
                        name=f"HL-{task_name}{tag}",
                        weight=weights["HL"] * share * tw,
                        dataset=robot(d, target="subtask", name=f"HL-{task_name}{tag}", lengths=lengths),
                    )
                )
        if "VI" in kinds and info["kind"] != "CE":
            vi = EpisodeDir(data_dir / f"VI-{task_name}")
            out.append(
                Source(
                    kind="VI",
                    name=f"VI-{task_name}",
                    weight=weights["VI"] * tw,
                    dataset=robot(vi, name=f"VI-{task_name}"),
                )
            )
        if "WD" in kinds:
            items = load_web(data_dir / f"WD-{task_name}.npz")
            out.append(
                Source(
                    kind="WD",
                    name=f"WD-{task_name}",
                    weight=weights["WD"] / len(meta["tasks"]),
                    dataset=TextImageDataset(items, name=f"WD-{task_name}"),
                )
            )
    if not out:
        raise ValueError(f"sources: no data for kinds {list(kinds)} among tasks {list(meta['tasks'])}")
    return out


def fit_tokenizers(data_dir: Path, meta: dict, out_dir: Path, *, horizon: int, fast_vocab: int) -> dict:
    """Stage 2: per-embodiment stats of state and chunk-relative actions; FAST fitted on the normalised
    chunks of every robot episode. Writes ``stats.json`` and ``fast/``; returns the stats."""
    from pi05 import fast
    from pi05.data.transforms import compute_stats, quantile_normalize

    out_dir.mkdir(parents=True, exist_ok=True)
    by_emb: dict[str, dict[str, list]] = {}
    for task_name, info in meta["tasks"].items():
        rel = info_relative_dims(info)
        eps = EpisodeDir(data_dir / f"{info['kind']}-{task_name}")
        acc = by_emb.setdefault(info["embodiment"], {"state": [], "actions": []})
        for i in range(len(eps)):
            ep = eps[i]
            acc["state"].append(ep.state)
            acc["actions"].append(relative_chunks(ep, horizon, rel).reshape(-1, ep.actions.shape[1]))
    stats = {
        emb: {"state": compute_stats(v["state"]), "actions": compute_stats(v["actions"])}
        for emb, v in by_emb.items()
    }
    chunks = []
    for task_name, info in meta["tasks"].items():
        rel = info_relative_dims(info)
        st = stats[info["embodiment"]]["actions"]
        q01, q99 = np.asarray(st["q01"]), np.asarray(st["q99"])
        eps = EpisodeDir(data_dir / f"{info['kind']}-{task_name}")
        for i in range(len(eps)):
            chunks.append(quantile_normalize(relative_chunks(eps[i], horizon, rel), q01, q99))
    dim = max(c.shape[-1] for c in chunks)
    flat = np.concatenate([np.pad(c, ((0, 0), (0, 0), (0, dim - c.shape[-1]))) for c in chunks])
    tok = fast.fit(flat, vocab_size=fast_vocab, scale=10, time_horizon=horizon)
    tok.save(out_dir / "fast")
    (out_dir / "stats.json").write_text(json.dumps(stats, indent=1))
    return stats
