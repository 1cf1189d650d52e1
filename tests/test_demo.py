"""``python -m sb3_gps.demo``: the training demo's outputs and settings (small settings; the full demo's numbers
are in ``benchmarks/results/demo/``)."""

from __future__ import annotations

import json

import pytest

from sb3_gps.demo.training import TrainingDemoSettings


@pytest.mark.slow
def test_training_demo_writes_model_evaluation_logs_and_gif(tmp_path, capsys, monkeypatch):
    from PIL import Image

    from sb3_gps import ConstrainedGPS
    from sb3_gps.demo.cli import main

    monkeypatch.setenv("MUJOCO_GL", "egl")
    # No command: ``train`` runs, as in ``make demo``.
    main(["--horizon", "30", "--iterations", "2", "--conditions", "1", "--eval-episodes", "2", "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    assert "held-out reset seeds 1000-1001" in printed and "rl-zoo3 PPO after 1M env steps" in printed

    record = json.loads((tmp_path / "evaluation.json").read_text())
    assert [e["seed"] for e in record["episodes"]] == [1000, 1001]
    assert all(e["length"] == 1000 for e in record["episodes"])  # Swimmer never terminates
    assert record["reference"]["mean_reward"] == pytest.approx(281.561)
    assert record["env_steps"] == 2 * 2 * 30  # two iterations of a policy and a q rollout per condition
    assert record["kept_iteration"] in (0, 1, 2)
    assert list((tmp_path / "tensorboard").rglob("events.out.tfevents.*")), "no TensorBoard event file"
    model = ConstrainedGPS.load(tmp_path / "model.zip")
    assert model.horizon == 30
    if record["gif"]:
        with Image.open(tmp_path / "policy.gif") as gif:
            assert gif.n_frames == 1 + 500 // 5


def test_training_demo_settings_reject_evaluation_on_training_or_selection_seeds():
    with pytest.raises(ValueError, match="held out"):
        TrainingDemoSettings(eval_seeds=(1, 2000))
    with pytest.raises(ValueError, match="held out"):
        TrainingDemoSettings(eval_seeds=(2003,))
    with pytest.raises(ValueError, match="iterations"):
        TrainingDemoSettings(iterations=0)
    assert TrainingDemoSettings().env_id == "Swimmer-v5"
