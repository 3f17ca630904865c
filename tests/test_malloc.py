"""glibc keeps what a forward frees, so the next forward does not page-fault it in again."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

import sparsekit.cli as cli_module

# Five forwards of a layer whose activations (4,096 floats a row) lie above glibc's default
# mmap threshold; prints the minor page faults they took.
FORWARDS = textwrap.dedent(
    """
    import resource, sys, torch
    if sys.argv[1] == "keep":
        from sparsekit.malloc import keep_freed_memory
        print(keep_freed_memory())
    weight = torch.randn(4096, 768)
    def forward():
        return torch.nn.functional.gelu(torch.randn(1000, 768) @ weight.T).sum()
    for _ in range(3):
        forward()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        forward()
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    """
)

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")


def forwards(mode: str, **env: str) -> list[str]:
    done = subprocess.run(
        [sys.executable, "-c", FORWARDS, mode],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, **env},
    )
    return done.stdout.split()


@linux_only
def test_kept_memory_takes_no_page_faults_where_glibc_s_defaults_take_one_per_page():
    assert int(forwards("plain")[-1]) > 1000  # 16 MB a forward, faulted in afresh: ~4,000
    keep, faults = forwards("keep")
    assert keep == "True" and int(faults) < 50


@linux_only
@pytest.mark.parametrize("setting", ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"])
def test_a_threshold_the_environment_sets_is_left_as_it_is(setting):
    assert forwards("keep", **{setting: "131072"})[0] == "False"


def test_every_command_runs_with_freed_memory_kept(cli, monkeypatch, tmp_path):
    calls: list[bool] = []
    monkeypatch.setattr(cli_module, "keep_freed_memory", lambda: calls.append(True) or True)
    recipe = tmp_path / "r.toml"
    recipe.write_text('[model]\npreset = "tiny"\n')
    cli("check", str(recipe))
    assert calls == [True]
