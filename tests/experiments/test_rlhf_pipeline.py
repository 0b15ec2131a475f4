import json
import os

import pytest

from experiments.rlhf import pipeline


def test_pipeline_runs_end_to_end_at_tiny_size_and_reruns_skip_finished_stages(tmp_path):
    out = str(tmp_path / "rlhf")
    args = ["--size", "tiny", "--out", out, "--no-progress", "--k", "3"]
    res = pipeline.main(args)
    for name in ("pretrained", "sft", "rlhf", "rlhf_kl0", "rlaif"):
        assert 0.0 <= res["models"][name]["true_score"] <= 1.0
    assert 0.0 <= res["rm_heldout_accuracy"] <= 1.0 and 0.0 <= res["ai_label_agreement"] <= 1.0
    for f in ("report.md", "ppo_curves.png", "true_scores.png", "results.json"):
        assert os.path.exists(os.path.join(out, f))
    for stage in ("pretrain", "sft", "reward", "ppo", "ppo-kl0", "ai-labeller", "reward-rlaif", "ppo-rlaif"):
        assert os.path.isdir(os.path.join(out, stage, "checkpoints")), stage
    assert os.path.exists(os.path.join(out, "preferences", "pairs.npz"))
    saved = json.load(open(os.path.join(out, "results.json")))
    assert len(saved["curves"]["rlhf"]) > 0
    # a rerun restores every finished stage from its checkpoint: same models, same scores
    again = pipeline.main(args + ["--stages", "rlhf"])
    assert again["models"]["rlhf"]["true_score"] == res["models"]["rlhf"]["true_score"]
    assert again["models"]["sft"]["true_score"] == res["models"]["sft"]["true_score"]
    # a stage is restored only under the flags it depends on: SFT with other demonstrations is refused, naming
    # the flag, before anything is trained
    with pytest.raises(ValueError, match=r"sft was started with other settings \(demos was 2000, now 500\)"):
        pipeline.main(args + ["--stages", "rlhf", "--demos", "500"])
    # other PPO flags on the same SFT and reward models: their stage folders copied into a new --out are restored
    import shutil
    other = str(tmp_path / "other-kl")
    for stage in ("pretrain", "sft", "preferences", "reward"):
        shutil.copytree(os.path.join(out, stage), os.path.join(other, stage))
    kl = pipeline.main(["--size", "tiny", "--out", other, "--no-progress", "--k", "3", "--stages", "rlhf",
                        "--kl-coef", "0.5"])
    assert kl["models"]["sft"]["true_score"] == res["models"]["sft"]["true_score"]
    assert kl["rm_heldout_accuracy"] == res["rm_heldout_accuracy"]
    assert not os.path.exists(os.path.join(other, "ppo-kl0"))  # only the stages asked for ran


def test_bad_arguments_fail_clearly(tmp_path):
    with pytest.raises(SystemExit):
        pipeline.main(["--size", "tiny", "--out", str(tmp_path), "--k", "1"])
