import subprocess
import sys
from pathlib import Path


def test_check_prints_the_resolved_recipe(cli, tmp_path):
    path = tmp_path / "r.toml"
    path.write_text('[strategy]\nname = "random"\ntkr = 0.5\n')
    code, out, _ = cli("check", str(path), "--set", "train.steps=4")
    assert code == 0
    assert 'name = "random"' in out and "steps = 4" in out and "tkr = 0.5" in out


def test_bad_recipe_exits_2_with_one_line_and_no_traceback(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text('[strategy]\nname = "random"\ntkr = 1.5\n')
    proc = subprocess.run(
        [sys.executable, "-m", "sparsekit", "check", str(path)], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        f"error: {path}: strategy.tkr: 1.5 is outside (0, 1]; use a ratio such as 0.5"
    )


def test_check_builds_the_strategy_on_the_detector(cli, tmp_path):
    # Seven ratios for the default sites of the default detector: training would refuse it, so
    # check does too, with the sites the ratios pair with.
    path = tmp_path / "r.toml"
    path.write_text(
        '[strategy]\nname = "random"\n'
        "[strategy.tokens]\nratios = [0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3]\n"
    )
    code, out, err = cli("check", str(path))
    assert code == 2 and out == "" and err.count("\n") == 1
    assert f"{path}: strategy.tokens.ratios: 7 values for the " in err
    assert "(the default sites of " in err and "give one per site" in err


def test_check_plugin_reports_every_check(cli):
    code, out, _ = cli("check-plugin", "random")
    assert code == 0 and out.strip().endswith("random: 12 passed, 0 failed")


def test_check_plugin_unknown_name_is_a_user_error(cli):
    code, _, err = cli("check-plugin", "nope")
    assert code == 2 and "unknown strategy 'nope'" in err


def test_no_command_prints_help_and_exits_2(cli):
    code, out, _ = cli()
    assert code == 2 and "COMMAND" in out


def test_every_package_folder_is_declared_in_pyproject():
    import tomllib

    root = Path(__file__).resolve().parents[1]
    tool = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    declared = set(tool["packages"])
    found = {
        ".".join(p.parent.relative_to(root).parts)
        for p in (root / "sparsekit").rglob("__init__.py")
    }
    found |= {
        ".".join(("sparsekit_plugins", *p.parent.relative_to(root / "plugins").parts))
        for p in (root / "plugins").rglob("__init__.py")
    }
    assert found <= declared, f"add {sorted(found - declared)} to [tool.setuptools] packages"


def test_an_interrupted_train_or_grid_says_how_to_resume(cli, monkeypatch, tmp_path):
    import sparsekit.commands.grid
    import sparsekit.commands.train

    def interrupt(args):
        raise KeyboardInterrupt

    for module in (sparsekit.commands.train, sparsekit.commands.grid):
        monkeypatch.setattr(module, "run", interrupt)
    recipe = Path(__file__).parent / "train" / "micro.toml"
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "last.pt").write_bytes(b"a checkpoint")
    code, _, err = cli("train", str(recipe), "--out", str(tmp_path / "t"), "--resume")
    assert code == 130
    assert err.strip() == (
        f"interrupted; {tmp_path / 't' / 'last.pt'}, the last checkpoint, is intact; continue "
        f"with the same command and --resume (--out {tmp_path / 't'})"
    )
    code, _, err = cli("grid", "g.toml", "--out", str(tmp_path / "g"))
    assert (code, err.strip()) == (
        130,
        f"interrupted; continue with the same command and --resume (--out {tmp_path / 'g'})",
    )
    code, _, err = cli("grid", "--merge", str(tmp_path / "a"), "--out", str(tmp_path / "m"))
    assert (code, err.strip()) == (130, "interrupted")


def test_a_ctrl_c_while_the_interpreter_shuts_down_after_a_command_prints_nothing():
    """Before, a Ctrl-C among the exit handlers (joining worker processes) printed a traceback."""
    child = (
        "import atexit, os, signal, sys, time\n"
        "atexit.register(lambda: (os.kill(os.getpid(), signal.SIGINT), time.sleep(0.2)))\n"
        "sys.argv = ['sparsekit', 'plugins']\n"
        "from sparsekit.cli import entry\n"
        "entry()\n"
    )
    done = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True)
    assert (done.returncode, done.stderr) == (0, "")
    assert "store3d" in done.stdout


def test_the_console_script_and_python_m_run_the_same_entry():
    import tomllib

    root = Path(__file__).parents[1]
    scripts = tomllib.loads((root / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"sparsekit": "sparsekit.cli:entry"}
    assert "from sparsekit.cli import entry" in (root / "sparsekit" / "__main__.py").read_text()


def test_warnings_print_as_one_line_without_source():
    # A command that warns (as evaluation does about skipped boxes) shows `warning: ...` only,
    # not Python's file:line and source line.
    script = (
        "import sys, warnings\n"
        "import sparsekit.commands.check as check\n"
        "from sparsekit import cli\n"
        "from sparsekit.eval.filters import SkippedBoxesWarning\n"
        "def run(args):\n"
        "    warnings.warn(SkippedBoxesWarning('gt.json: 3 of 9 boxes not evaluated'))\n"
        "    return 0\n"
        "check.run = run\n"
        "sys.exit(cli.main(['check', 'recipes/tiny/dense.toml']))\n"
    )
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=root, capture_output=True, text=True, check=False
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == "warning: gt.json: 3 of 9 boxes not evaluated\n"


def test_an_interrupted_demo_says_that_its_command_continues(cli, monkeypatch, tmp_path):
    """The demo resumes whatever its folder holds; before, a Ctrl-C said only "interrupted"."""
    import sparsekit.commands.demo

    def interrupt(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(sparsekit.commands.demo, "run", interrupt)
    code, _, err = cli("demo", "--out", str(tmp_path / "d"))
    assert (code, err.strip()) == (
        130,
        f"interrupted; the same command continues where it stopped (--out {tmp_path / 'd'})",
    )
