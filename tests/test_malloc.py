"""glibc keeps what a forward frees, so the next forward does not page-fault it in again."""

from __future__ import annotations

import ctypes
import os
import subprocess
import sys
import textwrap

import pytest

import sparsekit.cli as cli_module

# One 20 MiB block (an activation of the benchmark preset's size) allocated, written and freed
# in a fresh process; prints how much of it glibc had mapped for it alone, then how much it
# keeps for reuse once freed (`mallinfo2`: `hblkhd`, `fordblks`).
BLOCK = textwrap.dedent(
    """
    import ctypes, sys
    libc = ctypes.CDLL(None)
    class MallInfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
            "fordblks", "keepcost")]
    libc.mallinfo2.restype = MallInfo2
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    if sys.argv[1] == "keep":
        from sparsekit.malloc import keep_freed_memory
        print(keep_freed_memory())
    size = 20 << 20
    block = libc.malloc(size)
    ctypes.memset(block, 1, size)
    mapped = libc.mallinfo2().hblkhd
    libc.free(block)
    print(mapped, libc.mallinfo2().fordblks)
    """
)
MIB = 1 << 20

glibc = pytest.mark.skipif(
    not hasattr(ctypes.CDLL(None), "mallinfo2"), reason="glibc >= 2.33 (mallinfo2)"
)


def block(mode: str, **env: str) -> list[str]:
    done = subprocess.run(
        [sys.executable, "-c", BLOCK, mode],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, **env},
    )
    return done.stdout.split()


@glibc
def test_by_default_glibc_maps_a_large_block_and_hands_it_back_when_freed():
    mapped, kept = map(int, block("plain"))
    assert mapped >= 20 * MIB and kept < MIB  # the next forward page-faults it in again


@glibc
def test_kept_memory_comes_from_the_heap_and_stays_there_when_freed():
    done, mapped, kept = block("keep")
    assert done == "True" and int(mapped) < 20 * MIB and int(kept) >= 20 * MIB


@glibc
@pytest.mark.parametrize("setting", ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"])
def test_a_threshold_the_environment_sets_is_left_as_it_is(setting):
    assert block("keep", **{setting: "131072"})[0] == "False"


def test_every_command_runs_with_freed_memory_kept(cli, monkeypatch, tmp_path):
    calls: list[bool] = []
    monkeypatch.setattr(cli_module, "keep_freed_memory", lambda: calls.append(True) or True)
    recipe = tmp_path / "r.toml"
    recipe.write_text('[model]\npreset = "tiny"\n')
    cli("check", str(recipe))
    assert calls == [True]
