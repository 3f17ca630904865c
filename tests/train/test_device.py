"""Which device a command computes on: `bench --device` and a recipe's `train.device`."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from sparsekit.device import check_device, process_device, to_device
from sparsekit.errors import UserError


def test_cpu_is_a_device_everywhere():
    assert check_device("cpu", key="train.device") == torch.device("cpu")
    assert process_device("cpu", key="train.device") == torch.device("cpu")


@pytest.mark.parametrize(
    "name, message",
    [
        ("gpu", "'gpu' is not a device; use cpu or cuda"),
        ("mps", "'mps': only cpu and cuda are supported"),
        ("cpu:1", "'cpu:1': there is one CPU device; use cpu"),
    ],
)
def test_a_device_no_machine_runs_on_is_named_with_what_is_valid(name, message):
    with pytest.raises(UserError) as err:
        check_device(name, key="train.device", file="r.toml")
    assert (err.value.message, err.value.key, err.value.file) == (message, "train.device", "r.toml")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cuda_on_a_machine_without_one_is_refused_before_any_work():
    for name in ("cuda", "cuda:0"):
        with pytest.raises(UserError, match=f"'{name}': this machine has no CUDA device; use cpu"):
            process_device(name, key="train.device")


def test_a_batch_moves_its_tensors_and_per_sample_lists_and_keeps_the_rest():
    boxes = [torch.zeros(2, 9), torch.ones(1, 9)]
    batch = {"images": torch.rand(1, 2), "boxes": boxes, "scene": ["s"], "sample_token": ["t"]}
    moved = to_device(batch, torch.device("meta"))
    assert moved["images"].device.type == "meta"
    assert [b.device.type for b in moved["boxes"]] == ["meta", "meta"]
    assert moved["scene"] == ["s"] and moved["sample_token"] == ["t"]
    assert batch["images"].device.type == "cpu" and boxes[0].device.type == "cpu"  # a new dict


MICRO = Path(__file__).with_name("micro.toml")


def test_a_recipe_device_that_is_no_device_is_refused_when_read(cli, tmp_path):
    code, _, err = cli("check", str(MICRO), "--set", 'train.device="gpu"')
    assert code == 2
    assert err.strip() == (
        f"error: {MICRO} (--set train.device=\"gpu\"): train.device: 'gpu' is no device; use "
        "cpu, cuda or cuda:N"
    )


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_a_gpu_recipe_on_a_machine_without_one_is_checked_and_then_refused_before_any_work(
    cli, tmp_path
):
    """`check` passes it (the recipe may be meant for another machine); `train` and `eval`
    refuse it in one line, before a run folder or an evaluation exists."""
    gpu = ("--set", 'train.device="cuda"')
    assert cli("check", str(MICRO), *gpu)[0] == 0
    code, _, err = cli("train", str(MICRO), "--out", str(tmp_path / "run"), *gpu)
    assert code == 2 and not (tmp_path / "run").exists()
    assert err.strip().endswith("train.device: 'cuda': this machine has no CUDA device; use cpu")
    weights = tmp_path / "w.pt"
    torch.save({"model": {}}, weights)
    code, _, err = cli("eval", str(MICRO), "--checkpoint", str(weights),
                       "--out", str(tmp_path / "eval"), *gpu)  # fmt: skip
    assert code == 2 and not (tmp_path / "eval").exists()
    assert err.strip().endswith("train.device: 'cuda': this machine has no CUDA device; use cpu")


def test_one_gpu_named_for_every_process_of_a_distributed_run_is_refused(monkeypatch):
    """Under torchrun each process takes the GPU of its LOCAL_RANK; `cuda:N` would put them
    all on one (NCCL refuses two ranks on one device)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(UserError, match="'cuda:1' puts all 2 processes on one GPU; use cuda"):
        process_device("cuda:1", key="train.device")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert process_device("cuda", key="train.device") == torch.device("cuda:1")


def test_training_batches_are_page_locked_for_a_gpu_only(monkeypatch, tmp_path):
    import sparsekit.train.data as data_module
    from sparsekit.recipe import load_recipe

    pinned = []

    class Loader(data_module.DataLoader):
        def __init__(self, *args, **kwargs):
            pinned.append(kwargs["pin_memory"])
            super().__init__(*args, **{**kwargs, "pin_memory": False})  # no GPU here to pin for

    monkeypatch.setattr(data_module, "DataLoader", Loader)
    cache = f'data.cache_dir="{tmp_path}"'
    for device in ("cpu", "cuda"):
        recipe = load_recipe(MICRO, [f'train.device="{device}"', cache])
        next(iter(data_module.train_batches(recipe, 0, 1)(0, 0)))
    assert pinned == [False, True]
