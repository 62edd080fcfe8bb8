"""Stage recipes and the training CLI on the dummy model with the synthetic mixture."""

import json

import numpy as np
import pytest

from pi05.train.filters import reinit
from recipes import stages
from recipes.train import Args, run


def test_stage_recipes_differ_as_the_paper_says():
    assert {
        "pretrain",
        "posttrain",
        "pi0",
        "pi0-fast+flow",
        "no-WD",
        "no-ME",
        "no-CE",
        "no-HL",
        "no-VI",
    } <= set(stages.names())
    pre, post = stages.get("pretrain"), stages.get("posttrain")
    assert pre.flow_weight == 0 and pre.fast_targets and "CE" in pre.kinds and "VI" not in pre.kinds
    assert post.flow_weight == 10 and "CE" not in post.kinds and "VI" in post.kinds and post.reinit
    assert stages.get("pi0").ce_weight == 0 and not stages.get("pi0").fast_targets
    assert set(stages.get("pi0-fast+flow").kinds) == {"MM", "ME", "CE"}
    for kind in ("WD", "ME", "CE", "HL"):
        assert stages.get(f"no-{kind}").kinds == tuple(k for k in pre.kinds if k != kind)
    assert "VI" not in stages.get("no-VI").kinds
    with pytest.raises(ValueError, match=r"unknown name 'pretrian'; nearest \['pretrain'"):
        stages.get("pretrian")


def test_reinit_replaces_only_the_expert():
    # the dummy VLA's parameter paths, as a plain tree (building the model twice costs ~30 s on CPU)
    def tree(v):
        stream = {"q": np.full(2, v), "mlp": {"linear": np.full(2, v)}}
        return {
            "llm": {
                "embedder": {"table": np.full(2, v)},
                "blocks": {"streams": [stream, dict(stream)]},
                "final_norms": [{"scale": np.full(1, v)}, {"scale": np.full(1, v)}],
            },
            "head": {"action_in_proj": {"kernel": np.full(2, v)}},
        }

    m = reinit(tree(0.0), tree(1.0), (stages.EXPERT,))
    assert m["head"]["action_in_proj"]["kernel"][0] == 1 and m["llm"]["final_norms"][1]["scale"][0] == 1
    assert (
        m["llm"]["blocks"]["streams"][1]["q"][0] == 1
        and m["llm"]["blocks"]["streams"][1]["mlp"]["linear"][0] == 1
    )
    assert m["llm"]["blocks"]["streams"][0]["q"][0] == 0 and m["llm"]["embedder"]["table"][0] == 0
    assert m["llm"]["final_norms"][0]["scale"][0] == 0


@pytest.mark.slow
def test_dummy_model_trains_on_synthetic_mixture(tmp_path):
    out = tmp_path / "pre"
    args = Args(
        stage="pi0-fast+flow", out_dir=str(out), steps=24, batch_size=8, progress=False, episodes_per_source=3
    )
    res = run(args)
    losses = [r["loss"] for r in res.history]
    assert len(losses) == 24 // 5 + 1 and np.all(np.isfinite(losses))
    assert losses[-1] < 0.8 * losses[0], losses
    summary = json.loads((out / "summary.json").read_text())
    for name, w in summary["weights"].items():
        assert abs(summary["drawn"][name] - w) < 0.12, (name, summary)  # 192 draws
    assert (out / "loss.png").stat().st_size > 1000 and (out / "model.eqx").exists()
    assert (out / "checkpoints" / "24").is_dir()
