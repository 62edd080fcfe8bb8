"""The main job, shortened (a few steps of every stage), and its parts."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from recipes import experiment, experiment_data, experiment_eval

COMPARE = ("implicit-HL", "expert-HL")  # the shortened job's variants besides pi05 and random


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """Two embodiments (Panda ME, TIAGo MM), 2 demos each, 2 + 2 training steps, 2 unseen scenes."""
    p = dataclasses.replace(
        experiment.preset("tiny"),
        name="ci",
        tasks=(("dishes_in_sink", "ME"), ("laundry_in_basket", "MM")),
        eval_tasks=("dishes_in_sink",),
        eval_horizon={"dishes_in_sink": 10},
        image_size=16,
        model=experiment.ModelSize(patch_size=4),
        demos=2,
        task_demos={},
        openings={"dishes_in_sink": 2, "laundry_in_basket": 1},
        task_weights={"laundry_in_basket": 2.0},
        # The tiny preset keeps the drawer's state; here dishes keeps it and the laundry does not, so
        # the short job runs both kinds of prompt.
        proprio_tasks=("dishes_in_sink",),
        opening_steps=3,
        task_opening_steps={"laundry_in_basket": 4},
        eval_episodes=2,
        pretrain_steps=2,
        posttrain_steps=2,
        batch_size=4,
        # Worker processes (a 2-core CPU gets threads by default): the forked loader runs here.
        loader_processes=2,
    )
    out = tmp_path_factory.mktemp("run")
    return p, out, experiment.run(p, out, COMPARE, progress=False, video=False)


def test_main_job_writes_every_stage(short_run):
    _p, out, res = short_run
    for path in (
        "data/meta.json",
        "tokenizers/stats.json",
        "tokenizers/fast/tokenizer.json",
        "train/pi05/pretrain/model.eqx",
        "train/pi05/posttrain/model.eqx",
        "train/pi05/posttrain/model_last.eqx",  # the tiny preset's EMA: model.eqx holds the average
        "eval/pi05.json",
        "eval/random.json",
        "eval/implicit-HL.json",
        "eval/expert-HL.json",
        "report.md",
        "figures/comparison.png",
    ):
        assert (out / path).exists(), path
    # The EMA trains in post-training only; what the evaluation loads is the average, not the last step.
    post = out / "train/pi05/posttrain"
    assert not (out / "train/pi05/pretrain/model_last.eqx").exists()
    assert (post / "model.eqx").read_bytes() != (post / "model_last.eqx").read_bytes()
    assert json.loads((post / "summary.json").read_text())["ema_decay"] == _p.ema_decay == 0.99
    meta = json.loads((out / "data/meta.json").read_text())
    assert {t["embodiment"] for t in meta["tasks"].values()} == {"panda", "tiago"}
    assert all(t["vi_segments"] > 0 and t["web_items"] > 0 for t in meta["tasks"].values())
    dishes = meta["tasks"]["dishes_in_sink"]
    assert dishes["openings"] == 2 and dishes["opening_frames"] == 2 * (3 + _p.action_horizon)
    dishes_dir = json.loads((out / "data/ME-dishes_in_sink/meta.json").read_text())
    assert dishes_dir["control_mode"] == "end_effector"  # the preset's "ee" control, not the default
    laundry = meta["tasks"]["laundry_in_basket"]
    assert laundry["openings"] == 1 and laundry["opening_frames"] == 4 + _p.action_horizon  # its own length
    srcs = experiment_data.sources(
        out / "data", meta, horizon=_p.action_horizon, kinds=("ME", "HL"), weights={"ME": 2.0, "HL": 1.0}
    )
    by_name = {s.name: s for s in srcs}
    assert by_name["ME-dishes_in_sink-open"].weight == 1.0 and by_name["HL-dishes_in_sink-open"].weight == 0.5
    tw = experiment_data.sources(
        out / "data",
        meta,
        horizon=_p.action_horizon,
        kinds=("MM", "HL", "WD"),
        weights={"MM": 2.0, "HL": 1.0, "WD": 1.0},
        task_weights={"laundry_in_basket": 3.0},
    )
    tw_by_name = {s.name: s.weight for s in tw}
    assert tw_by_name["MM-laundry_in_basket"] == 6.0 and tw_by_name["HL-laundry_in_basket"] == 3.0
    assert tw_by_name["HL-dishes_in_sink"] == 1.0 and tw_by_name["WD-laundry_in_basket"] == 0.5  # WD unscaled
    # only frames whose whole chunk was recorded: 3 per opening
    assert len(by_name["ME-dishes_in_sink-open"].dataset.inner) == 2 * 3
    assert set(res["results"]) == {"pi05", "random", "implicit-HL", "expert-HL"}
    s = res["results"]["pi05"]["dishes_in_sink"]
    assert s["n"] == 2 and 0.0 <= s["progress"] <= 1.0 and len(s["progress_per_episode"]) == 2
    report = (out / "report.md").read_text()
    assert "dishes_in_sink" in report and "random" in report and "Checks" in report
    assert "Paired comparisons" in report  # π0.5 against each variant but random, scene by scene
    paired = json.loads((out / "results.json").read_text())["paired"]
    assert set(paired) == {"implicit-HL", "expert-HL"}
    assert paired["implicit-HL"]["tasks"]["dishes_in_sink"]["n"] == 2
    post = json.loads((out / "train/pi05/posttrain/summary.json").read_text())
    assert "VI" in post["kinds"] and "CE" not in post["kinds"] and np.isfinite(post["final"]["loss"])
    pre = json.loads((out / "train/pi05/pretrain/summary.json").read_text())
    assert np.isfinite(pre["final"]["loss"]) and pre["final"]["flow"] >= 0
    # The workers' counts came back: this process drew no example itself.
    assert pre["fast_memo"]["misses"] > 0 and pre["episode_cache"]["misses"] > 0, pre


def test_main_job_resumes_without_redoing_stages(short_run):
    p, out, res = short_run
    before = json.loads((out / "timings.json").read_text())
    mtime = (out / "train/pi05/posttrain/model.eqx").stat().st_mtime
    again = experiment.run(p, out, COMPARE, progress=False, video=False)
    assert again["results"] == json.loads(json.dumps(res["results"]))  # read back from eval/*.json
    assert json.loads((out / "timings.json").read_text()) == before
    assert (out / "train/pi05/posttrain/model.eqx").stat().st_mtime == mtime


def test_report_is_rewritten_from_the_eval_jsons_alone(short_run, tmp_path):
    """`pi05 report`: a copy holding only preset.json, eval/ and results.json gives the same report."""
    import shutil

    from recipes import cli

    _p, out, res = short_run
    run = tmp_path / "copy"
    shutil.copytree(out / "eval", run / "eval")
    shutil.copytree(out / "figures", run / "figures", ignore=shutil.ignore_patterns("comparison.png"))
    for name in ("preset.json", "results.json"):
        shutil.copy(out / name, run / name)
    got = experiment.report(run)
    assert got["results"] == json.loads(json.dumps(res["results"])) and got["checks"] == res["checks"]

    def body(path):  # the header's third line names the run directory
        return path.read_text().split("\n", 3)[3]

    assert body(run / "report.md") == body(out / "report.md")
    assert (run / "figures/comparison.png").stat().st_size > 0
    (run / "report.md").unlink()
    shutil.rmtree(run / "figures")  # the figure's folder is made; the loss curves are left out
    cli.main(["report", str(run)])
    assert (run / "figures/comparison.png").exists() and "loss_pretrain" not in (
        run / "report.md"
    ).read_text()
    with pytest.raises(FileNotFoundError, match=r"preset\.json"):
        experiment.report(tmp_path / "nothing")
    shutil.rmtree(run / "eval")
    with pytest.raises(FileNotFoundError, match="no evaluation"):
        experiment.report(run)


def test_evaluated_variants_are_not_trained_again(tmp_path):
    vs = [experiment.variant(n) for n in ("pi05", "random", "pi0", "implicit-HL")]
    assert experiment.evaluated_without_training(vs, tmp_path) == []
    (tmp_path / "pi05.json").write_text("{}")
    (tmp_path / "random.json").write_text("{}")
    # implicit-HL is not evaluated yet and needs pi05's model: pi05 trains (resumes) after all
    assert experiment.evaluated_without_training(vs, tmp_path) == ["random"]
    (tmp_path / "implicit-HL.json").write_text("{}")
    assert experiment.evaluated_without_training(vs, tmp_path) == ["pi05", "random", "implicit-HL"]


def test_latency_modes_on_the_trained_run(short_run):
    """`pi05 latency` on the short run: every mode, the same scenes, stalls only where they belong."""
    from recipes import experiment_latency

    p, out, _ = short_run
    assert experiment.Preset.from_dict(json.loads((out / "preset.json").read_text())) == p
    res = experiment_latency.run(out, episodes=2, delay=2, execute=3, progress=False)
    rows = {r["label"]: r for r in res["rows"]}
    assert list(rows) == ["no delay", "sync", "naive", "rtc"]
    assert rows["no delay"]["stall_steps"] == 0
    # sync stalls d steps every call; the asynchronous modes only on the first call
    assert rows["sync"]["stall_steps"] == 2 * rows["sync"]["calls"]
    assert rows["naive"]["stall_steps"] == rows["rtc"]["stall_steps"] == 2
    assert all(0.0 <= r["progress"] <= 1.0 and r["n"] == 2 for r in rows.values())
    paired = {d["mode"]: d for d in res["paired"] if d["task"] == "dishes_in_sink"}
    sync = np.asarray(rows["sync"]["progress_per_episode"])
    rtc = np.asarray(rows["rtc"]["progress_per_episode"])
    assert paired["rtc"]["mean"] == pytest.approx(float(np.mean(rtc - sync)))
    assert paired["rtc"]["better"] + paired["rtc"]["worse"] <= 2
    for name in ("latency.json", "latency.md", "latency.png"):
        assert (out / "latency" / name).exists()
    with pytest.raises(ValueError, match="--execute"):
        experiment_latency.run(out, delay=6, execute=6, progress=False)
    with pytest.raises(ValueError, match="--tasks"):
        experiment_latency.run(out, tasks=("make_tea",), progress=False)


def test_policy_model_chunk_inverts_the_output_path(short_run):
    """RTC's `prev` goes back into model space exactly: normalise(relative(absolute(a))) == a."""
    from pi05.data.transforms import quantile_unnormalize
    from recipes import experiment_latency

    p, out, _ = short_run
    _, model, layout, stats = experiment_latency.load_run(out)
    for name in ("dishes_in_sink", "laundry_in_basket"):  # EE Panda (no relative dims), joint TIAGo
        task = p.make_task(name)
        pol = experiment_eval.VLAPolicy(
            model, layout, stats, task, mode="flat", state_in_prompt=True, preset=p, chunk=p.action_horizon
        )
        rng = np.random.default_rng(0)
        a = rng.uniform(-1, 1, (2, p.action_horizon, task.action_dim)).astype(np.float32)
        state = rng.normal(size=(2, task.action_dim)).astype(np.float32)
        absolute = experiment_data.to_absolute(quantile_unnormalize(a, pol.a01, pol.a99), state, pol.rel)
        back = pol.model_chunk(absolute, state)
        assert back.shape == (2, p.action_horizon, model.config.action_dim)
        np.testing.assert_allclose(back[..., : task.action_dim], a, atol=1e-5)
        np.testing.assert_array_equal(back[..., task.action_dim :], 0.0)
    with pytest.raises(ValueError, match=r"VLAPolicy\.chunk"):
        experiment_eval.VLAPolicy(
            model, layout, stats, task, mode="flat", state_in_prompt=True, preset=p, chunk=99
        )


def test_expert_hl_policy_conditions_the_low_level_on_the_experts_subtask(short_run):
    """`expert_hl`: the subtask comes from the scripted expert's state machine, and the chunk is
    sampled with the expert attending to it (another subtask, other actions)."""
    import jax

    from embodiments.sim import experts, host
    from recipes import experiment_latency

    p, out, _ = short_run
    _, model, layout, stats = experiment_latency.load_run(out)
    task = p.make_task("dishes_in_sink", split=p.eval_split)
    sim = host.HostSim(task)
    state = sim.reset(jax.random.split(jax.random.key(3), 2))
    obs = {**jax.jit(task.observe_batch)(state), "prompt": ["put the items in the sink"] * 2, "sim": state}
    pol = experiment_eval.VLAPolicy(
        model, layout, stats, task, mode="expert_hl", state_in_prompt=False, preset=p
    )
    chunk = pol(obs, jax.random.key(0))
    assert chunk.shape == (2, p.execute, task.action_dim) and np.isfinite(chunk).all()
    _, kind, item = jax.vmap(experts.expert(task, cartesian=True))(state)
    want = []
    for i in range(2):
        lay = jax.tree.map(lambda x, i=i: np.asarray(x[i]), state.layout)
        want.append(experts.subtask_text(task, int(kind[i]), int(item[i]), lay))
    assert pol.subtasks == [want] and all(w.startswith("pick up the") for w in want)
    # The same call with another subtask in the prefix gives another chunk: the expert reads it.
    pol._expert_subtasks = lambda sim: ["close the drawer"] * 2
    assert not np.allclose(pol(obs, jax.random.key(0)), chunk)
    with pytest.raises(ValueError, match="needs 'sim'"):
        pol({k: v for k, v in obs.items() if k != "sim"}, jax.random.key(0))
    with pytest.raises(ValueError, match=r"VLAPolicy\.mode"):
        experiment_eval.VLAPolicy(model, layout, stats, task, mode="oracle", state_in_prompt=False, preset=p)


def test_prompt_state_dims_give_evaluation_the_prompt_training_had(short_run):
    """With `Preset.prompt_state_dims`, the evaluation prompt shows the same state dims as the training
    prompt of the same state (the gripper alone for `(-1,)`), not the whole state."""
    from pi05.data.transforms import Tokenize, quantile_normalize
    from recipes import experiment_latency

    p, out, _ = short_run
    _, model, layout, stats = experiment_latency.load_run(out)
    task = p.make_task("dishes_in_sink")
    state = np.array([[0.45, -0.1, 0.32, 0.0], [0.5, 0.1, 0.2, 1.0]], np.float32)  # hand xyz, gripper
    images = {c: np.zeros((2, p.image_size, p.image_size, 3), np.float32) for c in model.config.cameras}
    prompts = ["put the dishes in the sink"] * 2

    def texts(preset):
        pol = experiment_eval.VLAPolicy(
            model, layout, stats, task, mode="hierarchical", state_in_prompt=True, preset=preset
        )
        obs = pol.observation(images, state, prompts)
        toks, mask = np.asarray(obs.tokens), np.asarray(obs.token_mask)
        return pol, [layout.text.decode(toks[i][mask[i]].tolist()) for i in range(2)]

    gp = dataclasses.replace(p, prompt_state_dims=(-1,))
    pol, grip = texts(gp)
    _, full = texts(p)
    s = quantile_normalize(state, pol.s01, pol.s99)
    tok = Tokenize(layout, state_dims=(-1,))
    for i in range(2):
        ex = {"kind": "HL", "prompt": prompts[i], "target": "pick up the red cup", "state": s[i],
              "state_mask": np.ones(4, bool), "embodiment": "panda"}  # fmt: skip
        trained = tok(ex, np.random.default_rng(0))
        train_text = layout.text.decode(trained["tokens"][trained["token_mask"]].tolist())
        assert train_text.startswith(grip[i]) and "State: " in grip[i]
        assert len(grip[i].split("State: ")[1].split(";")[0].split()) == 1  # one state bin
        assert len(full[i].split("State: ")[1].split(";")[0].split()) == 4  # all four
    assert grip[0] != grip[1]  # open and closed gripper: different bins
    with pytest.raises(ValueError, match=r"Preset\.prompt_state_dims \(dishes_in_sink\).*out of range"):
        texts(dataclasses.replace(p, prompt_state_dims=(4,)))  # the Panda's state has 4 dims


def test_chunk_relative_round_trip():
    rng = np.random.default_rng(0)
    rel = experiment_data.relative_dims(12, holonomic=True)
    assert rel.tolist() == [False] * 3 + [True] * 8 + [False]
    assert experiment_data.relative_dims(8, holonomic=False).tolist() == [True] * 7 + [False]
    state = rng.normal(size=(3, 12)).astype(np.float32)
    chunk = rng.normal(size=(3, 5, 12)).astype(np.float32)
    relative = chunk.copy()
    relative[..., rel] -= state[:, None, rel]
    np.testing.assert_allclose(experiment_data.to_absolute(relative, state, rel), chunk, atol=1e-6)


def test_vi_segments_skip_done_and_single_steps():
    labels = ["pick a", "pick a", "place a", "pick b", "pick b", "pick b", "done", "done"]
    assert experiment_data._segments(labels) == [(0, 2, "pick a"), (3, 6, "pick b")]


def test_web_items_from_a_scene():
    img = np.zeros((16, 16, 3), np.uint8)
    boxes = np.array([[0.1, 0.6, 0.3, 0.8], [0.5, 0.1, 0.7, 0.3], [np.nan] * 4])
    items = experiment_data.web_items(img, ["red cup", "blue bowl", "green plate"], boxes, "x")
    qa = {it["prompt"]: it["target"] for it in items}
    assert qa["caption en"] == "a red cup and a blue bowl"  # the unseen plate is not described
    assert qa["how many items are there?"] == "two"
    assert qa["what colour is the cup?"] == "red"
    assert qa["which item is on the left?"] == "blue bowl"
    det = next(it for it in items if "boxes" in it)
    assert det["names"] == ["red cup", "blue bowl"] and det["boxes"].shape == (2, 4)


def test_projected_boxes_lie_in_the_image():
    import jax

    from embodiments.sim import household

    task = household.make("dishes_in_sink", image_size=16)
    layout, qpos, _ = jax.tree.map(np.asarray, jax.vmap(task.initial)(jax.random.split(jax.random.key(0), 2)))
    lay = jax.tree.map(lambda x: x[0], layout)
    boxes = experiment_data.project_boxes(task, lay, qpos[0], 16)
    seen = boxes[np.isfinite(boxes).all(1)]
    assert len(seen) >= 1, "the base camera should see the counter items"
    assert (seen >= 0).all() and (seen <= 1).all() and (seen[:, 2] > seen[:, 0]).all()


def test_summary_and_beats():
    r = {
        "points": np.array([2.0, 4.0, 0.0, 2.0]),
        "max_points": np.full(4, 4.0),
        "success": np.array([0, 1, 0, 0], bool),
        "follow": np.array([1, 1, 0, 1], bool),
    }
    s = experiment_eval.summarise(r)
    assert s["progress"] == pytest.approx(0.5) and s["success"] == pytest.approx(0.25)
    assert s["follow"] == pytest.approx(0.75) and s["follow_ci95"][0] < 0.75 < s["follow_ci95"][1]
    zero = experiment_eval.summarise({**r, "points": np.zeros(4)})
    assert experiment_eval.beats(s, zero)  # 0.5 ± 0.4 lies above 0 ± 0
    one_lucky = experiment_eval.summarise({**r, "points": np.array([0.0, 4.0, 0.0, 0.0])})
    assert not experiment_eval.beats(one_lucky, zero)  # 0.25 ± 0.49 overlaps 0
    high = experiment_eval.summarise({**r, "points": np.full(4, 3.0)})
    assert experiment_eval.beats(high, zero) and not experiment_eval.beats(zero, high)
    assert "follow_given_pick" not in s  # rubrics without "picked"
    # Language following among the episodes that picked anything: 1 of the 2 picks is the named item.
    lf = {**r, "follow": np.array([1, 0, 0, 0], bool), "picked": np.array([1, 1, 0, 0], bool)}
    g = experiment_eval.summarise(lf)
    assert g["follow"] == 0.25 and g["picked"] == 0.5
    assert g["follow_given_pick"] == 0.5 and g["follow_given_pick_counts"] == [1, 2]
    assert g["follow_given_pick_ci95"] == experiment_eval.wilson(1, 2)
    none = experiment_eval.summarise({**lf, "picked": np.zeros(4, bool), "follow": np.zeros(4, bool)})
    assert np.isnan(none["follow_given_pick"]) and none["follow_given_pick_ci95"] == (0.0, 1.0)


def test_preset_overrides_demos_and_weights():
    p = dataclasses.replace(
        experiment.preset("tiny"),
        demos=5,
        task_demos={"dishes_in_sink": 9},
        weights={"ME": 7.0},
        proprio=True,
    )
    assert p.demos_for("dishes_in_sink") == 9 and p.demos_for("laundry_in_basket") == 5
    assert p.scaled(data=0.5).demos_for("dishes_in_sink") == 4
    st = experiment._stage_for(experiment.variant("pi05"), "posttrain", p)
    assert dict(st.weights)["ME"] == 7.0 and "CE" not in st.kinds
    assert st.state_in_prompt
    q = dataclasses.replace(p, pretrain_weights={"WD": 3.0}, proprio=False, start_jitter=0.2)
    pre, post = (experiment._stage_for(experiment.variant("pi05"), s, q) for s in ("pretrain", "posttrain"))
    assert dict(pre.weights)["WD"] == 3.0 and dict(post.weights)["WD"] == dict(st.weights)["WD"]
    assert not pre.state_in_prompt and not post.state_in_prompt
    assert q.make_task("dishes_in_sink").config.start_jitter == 0.2
    assert q.make_task("laundry_in_basket").config.start_jitter == 0.0  # the TIAGo starts as before


def test_bad_names_and_presets_raise():
    with pytest.raises(ValueError, match="nearest"):
        experiment.variant("pi0-fsat")
    with pytest.raises(ValueError, match="preset"):
        experiment.preset("huge")
    with pytest.raises(ValueError, match="eval_tasks"):
        dataclasses.replace(experiment.preset("tiny"), eval_tasks=("items_in_drawer", "nope"))
    with pytest.raises(ValueError, match="patch_size"):
        dataclasses.replace(experiment.preset("tiny"), image_size=18)
    with pytest.raises(ValueError, match=r"Preset\.task_opening_steps"):
        dataclasses.replace(experiment.preset("tiny"), task_opening_steps={"laundry_in_basket": 0})
    with pytest.raises(ValueError, match=r"Preset\.task_opening_steps"):
        dataclasses.replace(experiment.preset("tiny"), task_opening_steps={"laundry": 40})
    with pytest.raises(ValueError, match=r"Preset\.openings"):
        dataclasses.replace(experiment.preset("tiny"), openings={"laundry": 3})
    with pytest.raises(ValueError, match=r"Preset\.task_weights"):
        dataclasses.replace(experiment.preset("tiny"), task_weights={"laundry": 2.0})
    with pytest.raises(ValueError, match=r"Preset\.task_weights"):
        dataclasses.replace(experiment.preset("tiny"), task_weights={"laundry_in_basket": 0.0})
    with pytest.raises(ValueError, match="no data left"):
        experiment._stage_for(experiment.Variant(name="x", drop=("MM", "ME", "CE", "HL", "WD")), "pretrain")


def test_preset_overrides_by_name():
    p = experiment.preset("tiny").overridden(
        [
            "model.patch_size=8",
            "posttrain_steps=3600",
            'task_weights={"items_in_drawer": 6}',
            'proprio_tasks=["items_in_drawer"]',
            'fixed_fixtures=["sink"]',
            'target_repeats={"language_following": 2}',
            "prompt_state_dims=[-1]",
            "ema_decay=0.995",
        ]
    )
    tiny = experiment.preset("tiny")
    assert (tiny.model.patch_size, tiny.posttrain_steps, tiny.proprio_tasks) == (4, 2700, ())
    assert tiny.fixed_fixtures == ("cabinet",) and tiny.openings["items_in_drawer"] == 128
    assert p.model.patch_size == 8 and p.model.width == tiny.model.width
    assert p.posttrain_steps == 3600 and p.task_weights == {"items_in_drawer": 6}
    assert p.proprio_tasks == ("items_in_drawer",) and p.name == "tiny"
    assert p.fixed_fixtures == ("sink",) and p.make_task("dishes_in_sink").config.fixed_fixtures == ("sink",)
    assert p.target_repeats == {"language_following": 2} and tiny.target_repeats == {}
    assert p.prompt_state_dims == (-1,) and tiny.prompt_state_dims is None
    assert p.ema_decay == 0.995
    for bad, match in [
        ("posttrain_step=3", "Preset has no field 'posttrain_step'"),
        ("model.patch=4", "ModelSize has no field 'patch'"),
        ("posttrain_steps", "expected field=value"),
        ("model.patch_size=5", "patch_size"),  # the preset's own check: 32 px in 5 px patches
        ('fixed_fixtures=["sofa"]', r"Preset\.fixed_fixtures"),
        ('distinct_colours=["laundry"]', r"Preset\.distinct_colours"),
        ('target_repeats={"dishes_in_sink": 2}', r"Preset\.target_repeats"),
        ('target_repeats={"language_following": 6}', r"Preset\.target_repeats"),
        ('target_repeats={"language_following": 2.5}', r"Preset\.target_repeats"),
        ("prompt_state_dims=[]", r"Preset\.prompt_state_dims"),
        ("prompt_state_dims=[0, 0]", r"Preset\.prompt_state_dims"),
        ("ema_decay=1.0", r"Preset\.ema_decay"),
        ("ema_decay=0", r"Preset\.ema_decay"),
    ]:
        with pytest.raises(ValueError, match=match):
            experiment.preset("tiny").overridden([bad])


def test_distinct_colours_give_every_item_of_the_named_tasks_its_own_colour():
    import jax
    import numpy as np

    p = experiment.preset("tiny").overridden(['distinct_colours=["language_following"]'])
    assert p.distinct_colours == ("language_following",)
    assert experiment.Preset.from_dict(dataclasses.asdict(p)).distinct_colours == p.distinct_colours
    keys = jax.random.split(jax.random.key(0), 32)
    for preset, distinct in ((p, True), (experiment.preset("tiny"), False)):
        task = preset.make_task("language_following", split="eval")
        assert task.config.distinct_colours == distinct
        cols = np.asarray(jax.vmap(lambda k, t=task: t.initial(k)[0].item_colour)(keys))
        repeats = sum(len(set(row)) < len(row) for row in cols.tolist())
        assert (repeats == 0) if distinct else (repeats > 0)
    assert not p.make_task("dishes_in_sink").config.distinct_colours


def test_presets_build_their_models():
    from recipes import experiment_train, zoo

    for name in experiment.PRESETS:
        p = experiment.preset(name)
        for head in ("pi05", "pi0"):
            cfg = experiment_train.model_config(p, head=head)
            assert zoo.param_counts(cfg)["total"] > 0
    small = zoo.param_counts(experiment_train.model_config(experiment.preset("small")))["total"]
    tiny = zoo.param_counts(experiment_train.model_config(experiment.preset("tiny")))["total"]
    assert small > 10 * tiny


def test_without_the_wrist_camera_the_scene_and_the_model_see_the_base_camera_only():
    import jax

    from embodiments.sim import host
    from recipes import experiment_train

    p = dataclasses.replace(experiment.preset("tiny"), wrist_camera=False, image_size=16)
    assert experiment_train.model_config(p).cameras == ("base_0_rgb",)
    assert experiment_train.model_config(experiment.preset("small")).cameras == (
        "base_0_rgb",
        "left_wrist_0_rgb",
    )
    for name in ("dishes_in_sink", "laundry_in_basket"):
        task = p.make_task(name)
        assert task.cameras == (task.robot.base_camera,) == ("base_0_rgb",)
        obs = jax.jit(task.observe_batch)(host.HostSim(task).reset(jax.random.split(jax.random.key(0), 2)))
        assert set(obs["images"]) == {"base_0_rgb"} and obs["images"]["base_0_rgb"].shape == (2, 16, 16, 3)
    both = dataclasses.replace(p, wrist_camera=True).make_task("dishes_in_sink")
    assert both.cameras == ("base_0_rgb", "left_wrist_0_rgb")


def test_scene_web_items_render_fresh_scenes():
    from embodiments.sim import household

    task = household.make("language_following", image_size=16)
    items = experiment_data.scene_web_items(task, 3, seed=5, size=16, where="lf-wd", batch=2)
    scenes = {it["where"] for it in items}
    assert scenes == {"lf-wd[0]", "lf-wd[1]", "lf-wd[2]"}  # the padded batch's extra scene dropped
    img = items[0]["images"]["base_0_rgb"]
    assert img.dtype == np.uint8 and img.shape == (16, 16, 3) and img.max() > img.min()
    dets = [it for it in items if "boxes" in it]
    assert len(dets) == 3 and all(np.isfinite(d["boxes"]).all() for d in dets)
    # Different scenes (not one scene three times).
    assert len({d["names"][0] + str(d["boxes"][0]) for d in dets}) == 3


def test_preset_unroll_changes_speed_not_numbers():
    """`Preset.unroll` reaches the model config; the unrolled model has the scanned one's weights and loss."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import jax.random as jr

    from pi05.train.losses import vla_loss
    from recipes import experiment_train, zoo

    p = dataclasses.replace(experiment.preset("tiny"), max_token_len=24, unroll=False)
    scanned = experiment_train.model_config(p)
    unrolled = experiment_train.model_config(dataclasses.replace(p, unroll=True))
    assert not scanned.unroll and unrolled.unroll and experiment.preset("tiny").unroll
    a, b = zoo.build(scanned, key=jr.key(3)), zoo.build(unrolled, key=jr.key(3))
    leaves = lambda m: jax.tree.leaves(eqx.filter(m, eqx.is_array))
    assert all(jnp.array_equal(x, y) for x, y in zip(leaves(a), leaves(b), strict=True))
    rng, n, L = np.random.default_rng(0), 4, 24
    cams, a_dim = scanned.cameras, p.action_dim
    batch = {
        "images": {c: jnp.asarray(rng.uniform(-1, 1, (n, 32, 32, 3)), jnp.float32) for c in cams},
        "image_masks": {c: jnp.ones((n,), bool) for c in cams},
        "state": jnp.asarray(rng.normal(size=(n, a_dim)), jnp.float32),
        "tokens": jnp.asarray(rng.integers(3, 500, (n, L)), jnp.int32),
        "token_mask": jnp.asarray(np.arange(L)[None] < rng.integers(8, L, (n, 1))),
        "token_ar_mask": jnp.asarray(np.arange(L)[None] >= 12).repeat(n, 0),
        "token_loss_mask": jnp.asarray(np.arange(L)[None] >= 12).repeat(n, 0),
        "token_expert_mask": jnp.asarray(np.arange(L)[None] < 12).repeat(n, 0),
        "actions": jnp.asarray(rng.normal(size=(n, 10, a_dim)), jnp.float32),
        "action_mask": jnp.ones((n, a_dim), bool),
        "flow_mask": jnp.ones((n,), bool),
    }
    loss = vla_loss(ce_weight=1.0, flow_weight=10.0)
    run = eqx.filter_jit(loss)  # eager, the two models' ops dispatched one by one took ~60 s on the CPU
    la, ma = run(a, batch, jr.key(1))
    lb, mb = run(b, batch, jr.key(1))
    assert np.isfinite(float(la)) and float(ma["ce"]) > 0 and float(ma["flow"]) > 0
    np.testing.assert_allclose(float(la), float(lb), rtol=1e-5)
    np.testing.assert_allclose(float(ma["flow"]), float(mb["flow"]), rtol=1e-5)


def test_place_while_empty_and_missed_grasps_in_the_summary_and_report():
    from types import SimpleNamespace

    pol = SimpleNamespace(
        mode="hierarchical",
        subtasks=[
            ["pick up the red cup", "put the red cup in the sink"],
            ["put the red cup in the sink"] * 2,
            ["pick up the red cup"] * 2,
        ],
        holding=[np.array([False, False]), np.array([True, False]), np.array([False, False])],
    )
    got = experiment_eval.place_while_empty(pol)  # type: ignore[arg-type]
    # calls x episodes: (pick, put-empty), (put-holding, put-empty), (pick, pick): 2 of 6, episode 1 only
    assert got == {"place_while_empty_calls": pytest.approx(1 / 3), "place_while_empty_episodes": 0.5}
    assert experiment_eval.place_while_empty(SimpleNamespace(mode="flat", subtasks=[], holding=[])) is None
    rubric = {
        "points": np.array([1.0, 0.0, 0.0, 2.0]),
        "max_points": np.full(4, 2.0),
        "success": np.array([False, False, False, True]),
        "follow": np.zeros(4, bool),
        "picked": np.array([True, False, False, True]),
        "missed_grasps": np.array([0, 3, 1, 2]),
        "missed_before_pick": np.array([0, 3, 1, 0]),
    }
    s = experiment_eval.summarise(rubric)
    assert s["missed_grasps"] == 1.5 and s["missed_before_pick"] == 0.5
    lo, hi = s["missed_before_pick_ci95"]
    assert lo < 0.5 < hi
    lines = experiment_eval.grasp_lines({"pi05": {"dishes_in_sink": {**s, **got}}}, ["dishes_in_sink"])
    assert "| pi05 | 0.50 / 1.5 / 0.50 / 0.33 |" in lines
    assert experiment_eval.grasp_lines({"pi05": {"t": {"progress": 0.1}}}, ["t"]) == []
