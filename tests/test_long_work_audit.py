"""Long work writes atomically and can be resumed; it shows progress (live on a terminal, a
line a minute in a log).

Kills are simulated deterministically: a write that raises, a child process whose file-size
limit kills it (SIGXFSZ) halfway through a write, or a child that SIGKILLs itself at a chosen
call. None of these tests sleeps to time a kill.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from long_work import micro_cache
from malformed import MICRO, one_error_line

from sparsekit.data.nuscenes_format import INCOMPLETE

ROOT = Path(__file__).resolve().parents[1]


class Killed(BaseException):
    """A kill, as far as the code under test can tell: nothing after it runs."""


def tree(root: Path) -> dict[str, bytes]:
    """Every file below `root` by relative path, with its bytes."""
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """The micro recipe's scenes, generated once."""
    return micro_cache(tmp_path_factory, "long-work-cache")


@pytest.fixture(scope="module")
def reference(cache, tmp_path_factory) -> dict[str, bytes]:
    """An uninterrupted export of the micro recipe's world."""
    from sparsekit.cli import main

    out = tmp_path_factory.mktemp("long-work-export") / "ds"
    assert (
        main(["data", "export", str(MICRO), "--out", str(out), "--set", f"data.cache_dir={cache}"])
        == 0
    )
    return tree(out)


def export(cli, cache: Path, out: Path, *extra: str) -> tuple[int, str, str]:
    return cli(
        "data", "export", str(MICRO), "--out", str(out), "--set", f"data.cache_dir={cache}", *extra
    )


# --- data export ----------------------------------------------------------------------------


def test_an_export_killed_among_its_tables_reads_as_absent_and_a_rerun_finishes_it(
    cli, cache, reference, tmp_path, monkeypatch
):
    """Before, the tables were written one by one into v1.0-mini/: a kill before the last left a
    folder the reader took for a dataset (missing visibility.json or splits.json went
    unnoticed), and a rerun refused it as "already holds v1.0-mini"."""
    import sparsekit.data.nuscenes_format as fmt

    write = fmt.atomic_write_bytes

    def killed_at_visibility(path: Path, data: bytes) -> None:
        if path.name == "visibility.json":
            raise Killed
        write(path, data)

    out = tmp_path / "ds"
    monkeypatch.setattr(fmt, "atomic_write_bytes", killed_at_visibility)
    with pytest.raises(Killed):
        export(cli, cache, out)
    monkeypatch.setattr(fmt, "atomic_write_bytes", write)
    assert not (out / "v1.0-mini").exists()
    code, _, err = export(cli, cache, out)
    assert (code, err) == (0, "")
    assert tree(out) == reference


def test_an_export_killed_mid_image_leaves_no_truncated_image_and_a_rerun_finishes_it(
    cli, cache, reference, tmp_path
):
    """Before, images were copied in place (shutil.copyfile): a kill mid-copy left a truncated
    JPEG under samples/, and a rerun refused the folder as another dataset's."""
    out = tmp_path / "ds"
    limit = 2000  # bytes: the first camera image is larger (the LIDAR_TOP files are empty)
    child = textwrap.dedent(
        f"""
        import resource, signal, sys
        from sparsekit.cli import main
        signal.signal(signal.SIGXFSZ, signal.SIG_DFL)  # Python ignores it; a kill, as the OS has it
        resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
        sys.exit(main(["data", "export", {str(MICRO)!r}, "--out", {str(out)!r},
                       "--set", "data.cache_dir={cache}"]))
        """
    )
    done = subprocess.run([sys.executable, "-c", child], capture_output=True, cwd=ROOT, timeout=120)
    assert done.returncode == -signal.SIGXFSZ, done.stderr.decode()[-2000:]
    images = [p for p in (out / "samples").rglob("*.jpg") if not p.name.startswith(".")]
    assert all(p.read_bytes().endswith(b"\xff\xd9") for p in images), "a truncated JPEG"
    assert not (out / "v1.0-mini").exists()
    code, _, err = export(cli, cache, out)
    assert (code, err) == (0, "")
    assert tree(out) == reference  # and the killed copy's temporary file is gone


def test_an_interrupted_export_s_folder_beside_a_whole_dataset_still_guards_its_images(
    cli, cache, tmp_path
):
    """A kill just after the tables were renamed into place leaves the in-progress folder: it
    must not let another version's export write over the images those tables name."""
    out = tmp_path / "ds"
    assert export(cli, cache, out)[0] == 0
    (out / INCOMPLETE).mkdir()
    image = next((out / "samples" / "CAM_FRONT").iterdir())
    image.write_bytes(b"the dataset's own")
    code, _, err = export(cli, cache, out, "--version", "v2")
    assert code == 2 and "already holds the images of another dataset" in one_error_line(err)
    assert image.read_bytes() == b"the dataset's own" and not (out / "v2").exists()


def test_the_in_progress_folder_is_no_version_name(cli, cache, tmp_path):
    code, _, err = export(cli, cache, tmp_path / "ds", "--version", INCOMPLETE)
    assert code == 2 and one_error_line(err).startswith("error: --version: ")
    assert not (tmp_path / "ds").exists()


# --- cache ----------------------------------------------------------------------------------


def test_atomic_cache_writes_get_the_umask_s_permissions_not_mkstemp_s(tmp_path):
    """Before, every cached scene, exported table and image was 0600 (mkstemp's mode): a cache
    or dataset shared with others was unreadable to them."""
    from sparsekit.atomic import atomic_write_bytes
    from sparsekit.data.cache import atomic_save_npz

    old = os.umask(0o022)
    try:
        atomic_write_bytes(tmp_path / "a.jpg", b"x")
        atomic_save_npz(tmp_path / "b.npz", {"a": np.zeros(2)})
    finally:
        os.umask(old)
    assert [(tmp_path / n).stat().st_mode & 0o777 for n in ("a.jpg", "b.npz")] == [0o644] * 2


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads /proc")
def test_scene_workers_end_when_the_command_that_started_them_is_killed(tmp_path):
    """Before, a SIGKILLed `data prepare` (OOM killer) left its spawned workers waiting for work
    for good, each holding torch in memory."""
    child = textwrap.dedent(
        f"""
        import os, signal
        import sparsekit.data.synthetic as syn
        from sparsekit.data.config import DataConfig

        def children(me):
            for pid in filter(str.isdigit, os.listdir("/proc")):
                try:
                    stat = open(f"/proc/{{pid}}/stat").read()
                except OSError:
                    continue
                if int(stat.rsplit(")", 1)[1].split()[1]) == me:
                    yield pid

        from tqdm import tqdm

        class KilledAtFirstScene(tqdm):
            def update(self, n=1):  # the first scene is back from a worker
                with open({str(tmp_path / "pids")!r}, "w") as f:
                    f.write(" ".join(children(os.getpid())))
                os.kill(os.getpid(), signal.SIGKILL)

        syn.progress_bar = lambda **options: KilledAtFirstScene(disable=True, **options)
        cfg = DataConfig(train_scenes=8, val_scenes=1, frames_per_scene=1, image_height=32,
                         image_width=96, cache_dir={str(tmp_path)!r})
        syn.synthetic_split(cfg, "train", workers=2)
        """
    )
    # No pipes: orphaned workers would hold them open, and the run would wait on them.
    with open(tmp_path / "stderr", "w") as err:
        code = subprocess.run(
            [sys.executable, "-c", child], stdout=subprocess.DEVNULL, stderr=err, cwd=ROOT
        ).returncode
    assert code == -signal.SIGKILL, (tmp_path / "stderr").read_text()[-2000:]
    pids = [int(p) for p in (tmp_path / "pids").read_text().split()]
    assert pids
    try:
        deadline = time.monotonic() + 15
        while not all(map(_gone, pids)) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert all(map(_gone, pids)), "orphaned scene workers"
    finally:
        for pid in pids:  # the test's own processes, should they have stayed
            if not _gone(pid):
                os.kill(pid, signal.SIGKILL)


# --- eval -----------------------------------------------------------------------------------


def test_a_submission_killed_mid_write_leaves_the_earlier_file_whole(tmp_path):
    """Before, predictions.json and gt.json were written in place: a kill mid-write left a
    truncated file that `sparsekit metrics` (or a grid's rerun) then read."""
    path = tmp_path / "predictions.json"
    path.write_text('{"earlier": true}')
    limit = 4096
    child = textwrap.dedent(
        f"""
        import resource, signal
        from sparsekit.eval.export import write_submission
        signal.signal(signal.SIGXFSZ, signal.SIG_DFL)
        resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
        write_submission({str(path)!r}, {{"s%d" % i: [] for i in range(2000)}})
        """
    )
    done = subprocess.run([sys.executable, "-c", child], capture_output=True, cwd=ROOT, timeout=60)
    assert done.returncode == -signal.SIGXFSZ, done.stderr.decode()[-2000:]
    assert json.loads(path.read_text()) == {"earlier": True}


@pytest.fixture(scope="module")
def run_dir(cache, tmp_path_factory) -> Path:
    """A one-step micro run folder on the cached scenes."""
    from sparsekit.cli import main

    out = tmp_path_factory.mktemp("long-work-run") / "run"
    assert main(["train", str(MICRO), "--out", str(out), "--set", f"data.cache_dir={cache}"]) == 0
    return out


STALE = ".eval.json.a1b2c3d4.tmp"  # what a kill before an atomic write's rename leaves


def test_eval_piped_shows_no_progress_and_sweeps_an_earlier_kill_s_temporary_file(
    cli, cache, run_dir, tmp_path
):
    """Before, the eval bar was drawn into a piped stderr (and a log), and each kill's temporary
    file stayed in --out for good."""
    out = tmp_path / "eval"
    out.mkdir()
    (out / STALE).write_text("half")
    code, _, err = cli(
        "eval", str(MICRO), "--checkpoint", str(run_dir / "final.pt"), "--out", str(out),
        "--set", f"data.cache_dir={cache}",
    )  # fmt: skip
    assert code == 0
    assert "frame/s" not in err and "\r" not in err
    assert all(line.startswith("warning: ") for line in err.splitlines())
    assert sorted(p.name for p in out.iterdir()) == ["eval.json", "gt.json", "predictions.json"]


def test_an_eval_killed_after_its_predictions_leaves_no_earlier_eval_json(
    cache, run_dir, tmp_path, monkeypatch
):
    """Before, a rerun killed between predictions.json and eval.json left the earlier eval.json
    beside the new predictions, reading as their scores."""
    import sparsekit.train.evaluate as evaluate
    from sparsekit.recipe import load_recipe

    out = tmp_path / "eval"
    out.mkdir()
    (out / "eval.json").write_text('{"NDS": 0.9}')

    def killed(*args, **kwargs):
        raise Killed

    monkeypatch.setattr(evaluate, "write_gt", killed)
    recipe = load_recipe(MICRO, [f"data.cache_dir={cache}"])
    with pytest.raises(Killed):
        evaluate.evaluate(recipe, run_dir / "final.pt", out, progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["predictions.json"]


def test_viz_piped_shows_no_progress_and_sweeps_an_earlier_kill_s_temporary_file(
    cli, run_dir, tmp_path
):
    out = tmp_path / "viz"
    out.mkdir()
    (out / ".bev.png.a1b2c3d4.tmp").write_bytes(b"half")
    code, _, err = cli("viz", str(run_dir), "--sample", "1", "--out", str(out))
    assert (code, err) == (0, "")
    assert all(not p.name.startswith(".") for p in out.iterdir())


def test_viz_on_a_terminal_ends_its_bar_at_the_frames_it_ran(run_dir, monkeypatch, capsys):
    """Before, the bar was closed before its last frame was counted: `1/3` for three frames."""
    import sparsekit.viz.capture as capture
    from sparsekit.recipe import load_recipe

    recipe = load_recipe(run_dir / "recipe.toml")
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)  # a terminal
    capture.record_sample(recipe, run_dir / "final.pt", 1, progress=True)
    last = capsys.readouterr().err.rstrip().split("\r")[-1]
    assert last.startswith("viz: 100%") and "2/2" in last


def test_a_scene_generated_again_sweeps_a_killed_generation_s_old_temporary_files_only(tmp_path):
    """Before, a generation killed mid-write left its temporary files in the cache for good.
    Young ones stay: another process may be generating the same scene into a shared cache."""
    import sparsekit.data.synthetic as syn
    from sparsekit.data.config import DataConfig

    cfg = DataConfig(
        train_scenes=1,
        val_scenes=1,
        frames_per_scene=1,
        image_height=32,
        image_width=96,
        cache_dir=str(tmp_path),
    )
    scene = syn.split_folder(cfg, "val") / "scene-0000"
    (scene / "CAM_FRONT").mkdir(parents=True)
    old = scene / "CAM_FRONT" / ".000.jpg.a1b2c3d4.tmp"
    old.write_bytes(b"half a JPEG")
    long_ago = time.time() - syn.STALE_SCENE_TEMP_AGE_S - 1
    os.utime(old, (long_ago, long_ago))
    young = scene / ".annotations.npz.e5f6g7h8.tmp"
    young.write_bytes(b"being written")
    syn.synthetic_split(cfg, "val", workers=1)
    assert (scene / "annotations.npz").is_file() and (scene / "CAM_FRONT" / "000.jpg").is_file()
    assert not old.exists() and young.exists()


def test_a_sweep_removes_the_temporary_file_a_kill_left_beside_its_plot_and_no_other(cli, tmp_path):
    plot = tmp_path / "s.png"
    mine = tmp_path / ".s.png.a1b2c3d4.tmp"
    mine.write_bytes(b"half a picture")
    other = tmp_path / ".s.png.bak.a1b2c3d4.tmp"  # the temporary file of `s.png.bak`
    other.write_bytes(b"another writer's")
    code, _, err = cli(
        "bench", str(MICRO), "--sweep", "tokens", "--plot", str(plot), "--repeats", "1"
    )
    assert (code, err) == (0, "")
    assert plot.is_file() and not mine.exists() and other.exists()
