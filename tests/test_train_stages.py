"""Later stages added on resume (lane scenes, a cool-down of the learning rates): the run equals
the one that had them from the start (its own file, so that the test runner can put it beside the
rest of the training script's tests)."""

from __future__ import annotations

import json

import pytest
from test_train_cli import _actors, _cli, _identical

from experiments import train as train_cli


def test_resume_that_adds_later_stages_equals_the_run_that_had_them(tmp_path):
    """A run stopped after 2 chunks (144 world-steps), whose ``config.json`` then gains lane
    scenes and a falling learning rate from world-step 144 on, resumes and ends bit for bit as
    the run started with that config, and apart from the run without them (8-step episodes, so
    scenes are redrawn); their flags are accepted on ``--resume``. A stage that would have begun
    before the checkpoint is refused, by the flags' check and by the checkpoint's, naming the
    field."""
    short = ("--env.episode-length", "8", "--total-env-steps", "184")  # 3 chunks
    lanes = ("--env.lane-fraction", "1.0", "--lane-from-env-steps", "144")
    lanes += ("--lr-final-fraction", "0.5", "--lr-decay-from-env-steps", "144")
    _cli(tmp_path / "full", *short, *lanes)
    _cli(tmp_path / "plain", *short)
    part = tmp_path / "part"
    _cli(part, *short, "--max-chunks", "2")
    early = ("--env.lane-fraction", "1.0", "--lane-from-env-steps", "143")
    with pytest.raises(ValueError, match=r"env\.lane_fraction \(config.json: 0\.0, now: 1\.0\)"):
        train_cli.parse(["--resume", "--out", str(part), *early])
    early_lr = ("--lr-final-fraction", "0.5", "--lr-decay-from-env-steps", "143")
    with pytest.raises(ValueError, match=r"lr_final_fraction \(config.json: 1\.0, now: 0\.5\)"):
        train_cli.parse(["--resume", "--out", str(part), *early_lr])
    # the checkpoint refuses it too, should config.json be edited by hand
    path = part / "config.json"
    meta = json.loads(path.read_text())
    meta["config"]["env"]["lane_fraction"] = 1.0
    meta["config"]["lane_from_env_steps"] = 143
    path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"env\.lane_fraction \(checkpoint: 0\.0, now: 1\.0\)"):
        train_cli.main(["--resume", "--out", str(part), "--no-progress"])
    meta["config"]["env"]["lane_fraction"] = 0.0
    meta["config"]["lane_from_env_steps"] = 0
    path.write_text(json.dumps(meta))
    train_cli.main(["--resume", "--out", str(part), "--no-progress", *lanes])
    resumed = json.loads(path.read_text())["config"]
    assert resumed["lane_from_env_steps"] == resumed["lr_decay_from_env_steps"] == 144
    full, plain = _actors(tmp_path / "full", 2), _actors(tmp_path / "plain", 2)
    for a, b, c in zip(full, _actors(part, 2), plain, strict=True):
        assert _identical(a, b) and not _identical(a, c)
