"""DynamicViT's distillation from the dense teacher: the loss terms by hand, the trainer's
frozen teacher, and an exact resume of a distilling run."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from sparsekit_plugins.dynamicvit import distillation

from sparsekit.errors import UserError
from sparsekit.recipe import load_recipe
from sparsekit.train.data import train_batches
from sparsekit.train.distributed import World
from sparsekit.train.loop import LAST, Trainer, train

MICRO = Path(__file__).with_name("micro.toml")


def output(features: torch.Tensor, heat: torch.Tensor | None = None) -> SimpleNamespace:
    proposals = None if heat is None else SimpleNamespace(logits=heat)
    return SimpleNamespace(features=features, proposals=proposals)


def test_token_distillation_is_the_mean_squared_difference_over_kept_tokens():
    teacher = torch.zeros(1, 2, 1, 3)  # [B * V, C, h, w]: three tokens of two channels
    student = teacher.clone()
    student[0, :, 0, 0] = torch.tensor([1.0, 3.0])  # kept
    student[0, :, 0, 2] = torch.tensor([10.0, 10.0])  # not kept: no loss
    kept = torch.tensor([[True, True, False]])
    terms = distillation(output(student), output(teacher), kept, 0.5)
    # (1 + 9 + 0 + 0) / 4 elements, times the weight.
    assert terms == {"token_distill": pytest.approx(0.5 * 10.0 / 4)}
    none = distillation(output(student), output(teacher), torch.zeros(1, 3, dtype=bool), 0.5)
    assert none["token_distill"].item() == 0.0


def test_heat_map_distillation_is_the_kl_of_the_class_sigmoids():
    features = torch.zeros(1, 2, 1, 2)
    kept = torch.ones(1, 2, dtype=bool)
    teacher_heat = torch.zeros(1, 1, 2, 2)  # [B, V, N, K]: p = 0.5 everywhere
    student_heat = teacher_heat.clone()
    student_heat[0, 0, 0, 1] = 2.0
    terms = distillation(output(features, student_heat), output(features, teacher_heat), kept, 2.0)
    q = 1 / (1 + math.exp(-2.0))
    kl = 0.5 * math.log(0.5 / q) + 0.5 * math.log(0.5 / (1 - q))
    # Summed over the two classes, averaged over the two tokens, times the weight.
    assert terms["heat_distill"].item() == pytest.approx(2.0 * kl / 2, rel=1e-6)
    same = distillation(output(features, teacher_heat), output(features, teacher_heat), kept, 2.0)
    assert same["heat_distill"].item() == pytest.approx(0.0, abs=1e-7)


def distilling(init: Path, *extra: str) -> list[str]:
    return [
        "strategy.name=dynamicvit",
        "strategy.tkr=0.5",
        "strategy.warmup=linear",
        "strategy.warmup_steps=2",
        f"train.init={init}",
        *extra,
    ]


@pytest.fixture(scope="module")
def dense(cache, tmp_path_factory) -> Path:
    return train(load_recipe(MICRO, ["train.steps=2"]), tmp_path_factory.mktemp("dense"))


def test_the_teacher_is_the_frozen_dense_init_run_on_the_students_batch(dense, tmp_path):
    recipe = load_recipe(MICRO, distilling(dense))
    trainer = Trainer(recipe, tmp_path, lambda: train_batches(recipe, 0, 1), World(0, 1))
    teacher = trainer.teacher
    assert teacher is not None and not teacher.training
    assert not any(p.requires_grad for p in teacher.parameters())
    own = trainer.model.state_dict()
    assert all(torch.equal(v, own[k]) for k, v in teacher.state_dict().items())
    frozen = {k: v.clone() for k, v in teacher.state_dict().items()}
    batches = trainer.stream()
    batch = next(batches)
    # Step 0 of the warm-up keeps every token, so the loss compares the student's training
    # pass (batch statistics in the stem's BatchNorm) with the teacher's inference pass over
    # every token, on the same batch.
    student = copy.deepcopy(trainer.model).train()
    with torch.no_grad():
        mine = student(batch, step=0).features
        theirs = teacher.image_outputs(batch).features
    first = trainer.step(batch)
    expected = 0.5 * ((mine - theirs) ** 2).mean().item()
    assert expected > 0 and first["strategy.token_distill"] == pytest.approx(expected, rel=1e-5)
    trainer.position.step = 2  # past the warm-up: tokens dropped, the features differ
    later = trainer.step(next(batches))
    assert later["strategy.token_distill"] > 0 and later["strategy.heat_distill"] > 0
    assert all(torch.equal(v, frozen[k]) for k, v in teacher.state_dict().items())


def test_distilling_without_an_init_checkpoint_is_a_user_error(cache, tmp_path):
    recipe = load_recipe(MICRO, ["strategy.name=dynamicvit", "strategy.tkr=0.5"])
    with pytest.raises(UserError, match="distils from a dense teacher") as err:
        Trainer(recipe, tmp_path, lambda: train_batches(recipe, 0, 1), World(0, 1))
    assert err.value.key == "train.init" and err.value.file == str(MICRO)
    off = load_recipe(MICRO, ["strategy.name=dynamicvit", "strategy.distill_weight=0"])
    assert Trainer(off, tmp_path, lambda: train_batches(off, 0, 1), World(0, 1)).teacher is None


def test_a_distilling_run_resumes_exactly(dense, tmp_path, monkeypatch):
    recipe = load_recipe(MICRO, distilling(dense))
    straight = train(recipe, tmp_path / "straight")
    real = Trainer.step
    calls = {"n": 0}

    def killed_after_the_checkpoint(self, batch):
        calls["n"] += 1
        if calls["n"] == 3:  # last.pt holds step 2
            raise KeyboardInterrupt
        return real(self, batch)

    monkeypatch.setattr(Trainer, "step", killed_after_the_checkpoint)
    with pytest.raises(KeyboardInterrupt):
        train(recipe, tmp_path / "killed")
    monkeypatch.setattr(Trainer, "step", real)
    saved = torch.load(tmp_path / "killed" / LAST, weights_only=True)
    assert saved["position"]["step"] == 2
    resumed = train(recipe, tmp_path / "killed", resume=True)
    a = torch.load(straight, weights_only=True)["model"]
    b = torch.load(resumed, weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a), "the resumed run differs from a straight one"
    log = (tmp_path / "killed" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in log] == [1, 2, 3, 4]


def test_image_outputs_are_what_the_full_forward_computes(dense):
    from sparsekit.train.build import build_detector, load_weights

    recipe = load_recipe(MICRO)
    model = build_detector(recipe)
    load_weights(model, dense)
    model.eval()
    batch = next(iter(train_batches(recipe, 0, 1)(0, 0)))
    with torch.no_grad():
        full, images = model(batch), model.image_outputs(batch)
    torch.testing.assert_close(images.features, full.features, atol=1e-5, rtol=1e-5)
    assert images.proposals is not None and full.proposals is not None
    torch.testing.assert_close(images.proposals.logits, full.proposals.logits, atol=1e-5, rtol=1e-5)
