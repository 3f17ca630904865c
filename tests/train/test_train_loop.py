"""The training loop: exact resume after a kill, NaN handling, torchrun, evaluation output."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from sparsekit.recipe import load_recipe
from sparsekit.train.loop import LAST, TrainingDiverged, lr_factor, train

MICRO = Path(__file__).with_name("micro.toml")


def weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, weights_only=True)["model"]


def test_lr_warms_up_linearly_then_decays_by_cosine():
    assert lr_factor(0, 4, 20, 0.0) == 0.25
    assert lr_factor(3, 4, 20, 0.0) == 1.0
    assert lr_factor(4, 4, 20, 0.1) == pytest.approx(1.0)
    assert lr_factor(12, 4, 20, 0.0) == pytest.approx(0.5)
    assert lr_factor(20, 4, 20, 0.1) == pytest.approx(0.1)


def test_training_writes_recipe_metrics_and_checkpoints(cache, tmp_path):
    final = train(load_recipe(MICRO), tmp_path)
    assert final == tmp_path / "final.pt" and (tmp_path / LAST).is_file()
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2, 3, 4]
    assert all(torch.isfinite(torch.tensor(x["loss"])) for x in lines)
    assert load_recipe(tmp_path / "recipe.toml").train == load_recipe(MICRO).train


@pytest.mark.parametrize("clip", [0.0, 1e-3])
def test_the_logged_gradient_norm_is_the_one_before_clipping(cache, tmp_path, clip):
    from sparsekit.train.data import train_batches
    from sparsekit.train.distributed import World
    from sparsekit.train.loop import Trainer

    recipe = load_recipe(MICRO, [f"train.grad_clip={clip}"])
    trainer = Trainer(recipe, tmp_path, lambda: train_batches(recipe, 0, 1), World(0, 1))
    record = trainer.step(next(trainer.stream()))
    grads = [p.grad for p in trainer.model.parameters() if p.grad is not None]
    after = float(torch.linalg.vector_norm(torch.stack([g.norm() for g in grads])))
    if clip:  # the gradients were scaled down to the limit; the record keeps their norm
        assert after == pytest.approx(clip, rel=1e-3) and record["grad_norm"] > 100 * clip
    else:
        assert record["grad_norm"] == pytest.approx(after, rel=1e-5)


def test_resume_after_a_kill_continues_exactly(cache, tmp_path):
    straight = train(load_recipe(MICRO), tmp_path / "straight")
    run = tmp_path / "killed"
    env = {**os.environ, "SPARSEKIT_CACHE": str(cache)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "sparsekit", "train", str(MICRO), "--out", str(run)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 240
    while not (run / LAST).exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    step = torch.load(run / LAST, weights_only=True)["position"]["step"]
    assert step in (2, 4)
    resumed = train(load_recipe(MICRO), run, resume=True)
    a, b = weights(straight), weights(resumed)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), "resumed weights differ from a straight run"
    steps = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]


def test_nan_loss_stops_with_a_clear_error_and_keeps_the_last_good_checkpoint(
    cache, tmp_path, monkeypatch
):
    from sparsekit.model.detector import Detector

    real = Detector.losses
    calls = {"n": 0}

    def poisoned(self, out, batch, teacher=None):
        losses = real(self, out, batch, teacher)
        calls["n"] += 1
        if calls["n"] == 3:
            losses["loss"] = losses["loss"] * float("nan")
        return losses

    monkeypatch.setattr(Detector, "losses", poisoned)
    with pytest.raises(TrainingDiverged, match="loss is nan at step 2"):
        train(load_recipe(MICRO), tmp_path)
    kept = torch.load(tmp_path / LAST, weights_only=True)
    assert kept["position"]["step"] == 2
    assert all(torch.isfinite(v).all() for v in kept["model"].values() if v.is_floating_point())


def test_resume_without_a_checkpoint_is_a_user_error(cache, tmp_path, cli):
    code, _, err = cli("train", str(MICRO), "--out", str(tmp_path), "--resume")
    assert code == 2 and "nothing to resume" in err


def test_a_failed_resume_leaves_the_run_folder_as_it_was(cache, tmp_path, cli):
    # The run's own recipe (a resume with another one is refused before the checkpoint is read).
    own = "# the run's own recipe\n" + load_recipe(MICRO).to_toml()
    (tmp_path / "recipe.toml").write_text(own)
    (tmp_path / LAST).write_bytes(b"not a checkpoint")
    code, _, err = cli("train", str(MICRO), "--out", str(tmp_path), "--resume")
    assert code == 2 and LAST in err
    assert (tmp_path / "recipe.toml").read_text() == own
    assert (tmp_path / LAST).read_bytes() == b"not a checkpoint"


def test_two_processes_train_with_torchrun_on_gloo(cache, tmp_path):
    env = {**os.environ, "SPARSEKIT_CACHE": str(cache), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "2",
            "--master_port",
            "29517",
            "-m",
            "sparsekit",
            "train",
            str(MICRO),
            "--out",
            str(tmp_path),
            "--set",
            "train.steps=2",
            "--set",
            "train.batch_size=1",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "final.pt").is_file()
    steps = [json.loads(x)["step"] for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2]


def test_eval_writes_the_metrics_of_the_data_issue(cache, tmp_path, cli):
    code, out, _ = cli("train", str(MICRO), "--out", str(tmp_path / "run"))
    final = tmp_path / "run" / "final.pt"
    assert (code, out.splitlines()[-1]) == (0, f"trained micro (strategy dense): {final}")
    code, out, _ = cli("eval", str(MICRO), "--checkpoint", str(final), "--out", str(tmp_path / "e"))
    assert code == 0 and "NDS" in out
    summary = json.loads((tmp_path / "e" / "eval.json").read_text())
    for key in ("mAP", "NDS", "mAP_RA", "NDS_RA", "NDS_RM"):
        assert 0.0 <= summary[key] <= 1.0
    assert summary["frames"] == 3
    assert (summary["recipe"], summary["strategy"]) == ("micro", "dense")
    assert (tmp_path / "e" / "predictions.json").is_file() and (
        tmp_path / "e" / "gt.json"
    ).is_file()


def test_eval_runs_on_the_threads_train_threads_names(cache, tmp_path, monkeypatch):
    from sparsekit.train import evaluate as evaluation

    final = train(load_recipe(MICRO), tmp_path / "run")
    seen = []
    real = evaluation.build_detector

    def build(recipe):  # the thread count the predictions run on
        seen.append(torch.get_num_threads())
        return real(recipe)

    monkeypatch.setattr(evaluation, "build_detector", build)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        evaluation.evaluate(load_recipe(MICRO, ["train.threads=1"]), final, tmp_path / "e1")
        evaluation.evaluate(load_recipe(MICRO, ["train.threads=0"]), final, tmp_path / "e0")
    finally:
        torch.set_num_threads(before)
    assert seen == [1, 1]  # 0 leaves torch's setting as it is


def test_too_few_scenes_for_a_batch_is_a_user_error_not_a_hang(cache, tmp_path):
    from sparsekit.errors import UserError

    recipe = load_recipe(MICRO, ["data.train_scenes=1", "data.clip_frames=0", "train.batch_size=2"])
    with pytest.raises(UserError, match="no full batch"):
        train(recipe, tmp_path)


def test_init_lr_scale_slows_the_pretrained_weights_not_the_new_scorers(cache, tmp_path):
    from sparsekit.train.data import train_batches
    from sparsekit.train.distributed import World
    from sparsekit.train.loop import Trainer

    init = train(load_recipe(MICRO, ["train.steps=2"]), tmp_path / "dense")
    recipe = load_recipe(
        MICRO,
        [
            "strategy.name=dynamicvit",
            "strategy.tkr=0.5",
            f"train.init={init}",
            "train.init_lr_scale=0.01",
            "train.lr=1e-3",
            "train.weight_decay=0.0",
            "train.lr_warmup_steps=0",
        ],
    )
    trainer = Trainer(recipe, tmp_path / "ft", lambda: train_batches(recipe, 0, 1), World(0, 1))
    before = {k: v.detach().clone() for k, v in trainer.model.named_parameters()}
    trainer.step(next(trainer.stream()))
    moved = {
        k: (v.detach() - before[k]).abs().max().item() for k, v in trainer.model.named_parameters()
    }
    new = [k for k in moved if k.startswith("strategy.")]
    old = [k for k in moved if not k.startswith("strategy.")]
    assert new and old
    # Adam's first step moves a parameter by lr * g / (|g| + eps): at most the group's lr
    # (up to float32 rounding of the weights).
    assert max(moved[k] for k in old) <= 1e-5 * 1.02
    assert max(moved[k] for k in new) > 1e-4


def test_init_lr_scale_outside_its_range_is_a_user_error(cli, tmp_path):
    code, _, err = cli(
        "train", str(MICRO), "--out", str(tmp_path), "--set", "train.init_lr_scale=0"
    )
    assert code == 2 and "init_lr_scale" in err and "(0, 1]" in err
