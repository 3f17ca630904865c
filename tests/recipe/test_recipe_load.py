import warnings
from pathlib import Path

import pytest

from sparsekit import registry
from sparsekit.errors import UserError
from sparsekit.model.config import DetectorConfig
from sparsekit.recipe import load_recipe


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def error_of(path, overrides=()) -> UserError:
    with pytest.raises(UserError) as info:
        load_recipe(path, list(overrides))
    return info.value


def test_base_chain_merges_deeply_with_the_child_on_top(tmp_path):
    write(tmp_path, "base/a.toml", "seed = 1\n[train]\nsteps = 5\nlr = 0.1\n")
    write(tmp_path, "base/b.toml", 'base = "a.toml"\n[train]\nsteps = 7\n')
    child = write(
        tmp_path, "c.toml", 'base = "base/b.toml"\n[strategy]\nname = "random"\ntkr = 0.3\n'
    )
    r = load_recipe(child)
    assert (r.seed, r.train.steps, r.train.lr) == (1, 7, 0.1)
    assert (r.strategy.name, r.strategy.tkr) == ("random", 0.3)
    assert r.name == "c"


def test_set_overrides_apply_after_the_chain(tmp_path):
    path = write(tmp_path, "r.toml", '[strategy]\nname = "random"\ntkr = 0.5\n')
    r = load_recipe(
        path,
        [
            "strategy.tkr=0.25",
            "train.steps=3",
            "strategy.buffer=store",
            "strategy.tokens.ratios=[0.5]",
            "strategy.tokens.layers=[3]",
        ],
    )
    assert (r.strategy.tkr, r.train.steps, r.strategy.buffer) == (0.25, 3, "store")
    assert r.strategy.tokens.ratios == [0.5]


def test_resolved_recipe_round_trips_through_toml(tmp_path):
    path = write(tmp_path, "r.toml", '[strategy]\nname = "random"\ntkr = 0.5\n[train]\nsteps = 9\n')
    r = load_recipe(path)
    out = tmp_path / "run" / "recipe.toml"
    r.write(out)
    again = load_recipe(out)
    assert again.strategy == r.strategy and again.train == r.train and again.seed == r.seed


def test_unknown_strategy_lists_the_registered_names(tmp_path):
    err = error_of(write(tmp_path, "r.toml", '[strategy]\nname = "randon"\n'))
    assert err.file.endswith("r.toml") and err.key == "strategy.name"
    assert "'randon'" in err.message and "did you mean 'random'" in err.message
    assert f"registered: {', '.join(registry.names())}" in err.message


@pytest.mark.parametrize("tkr", ["0", "1.5", "-0.2"])
def test_ratio_outside_zero_one_is_rejected(tmp_path, tkr):
    err = error_of(write(tmp_path, "r.toml", f'[strategy]\nname = "random"\ntkr = {tkr}\n'))
    assert err.key == "strategy.tkr" and "outside (0, 1]" in err.message


def test_unknown_key_suggests_the_nearest_valid_one(tmp_path):
    err = error_of(write(tmp_path, "r.toml", "[train]\nstpes = 3\n"))
    assert err.key == "train.stpes" and "did you mean 'steps'" in err.message


def test_unknown_strategy_key_is_checked_by_the_strategy(tmp_path):
    err = error_of(write(tmp_path, "r.toml", '[strategy]\nname = "random"\nbufer = "store"\n'))
    assert err.key == "strategy.bufer" and "did you mean 'buffer'" in err.message


def test_unknown_top_level_table_is_rejected(tmp_path):
    err = error_of(write(tmp_path, "r.toml", "[trian]\nsteps = 3\n"))
    assert err.key == "trian" and "did you mean 'train'" in err.message


@pytest.mark.parametrize(
    ("text", "key", "fragment"),
    [
        ('[train]\nsteps = "ten"\n', "train.steps", "expected an integer"),
        ("[train]\nsteps = 2.5\n", "train.steps", "expected an integer"),
        ("[train]\nbf16 = 1\n", "train.bf16", "expected true or false"),
        ('[strategy]\nname = "random"\ntkr = "half"\n', "strategy.tkr", "expected a number"),
        (
            '[strategy]\nname = "random"\nbuffer = "keep"\n',
            "strategy.buffer",
            "one of 'drop', 'store'",
        ),
        (
            '[strategy]\nname = "random"\n[strategy.tokens]\nratios = [0.5, "x"]\n',
            "strategy.tokens.ratios[1]",
            "expected a number",
        ),
        (
            '[strategy]\nname = "random"\n[strategy.tokens]\nlayers = "2,3"\n',
            "strategy.tokens.layers",
            "got a string '2,3'; expected an array of integers",
        ),
        (
            '[strategy]\nname = "random"\n[strategy.tokens]\nratios = 0.5\n',
            "strategy.tokens.ratios",
            "got float 0.5; expected an array of numbers",
        ),
        ("seed = true\n", "seed", "expected an integer"),
        ("train = 3\n", "train", "expected a table"),
    ],
)
def test_wrong_types_name_the_key_and_the_expected_type(tmp_path, text, key, fragment):
    err = error_of(write(tmp_path, "r.toml", text))
    assert err.key == key and fragment in err.message


def test_toml_syntax_error_names_the_line(tmp_path):
    err = error_of(write(tmp_path, "r.toml", "seed = 1\n[train\nsteps = 2\n"))
    assert "TOML syntax error" in err.message and "line 2" in err.message


def test_missing_base_file_is_named(tmp_path):
    err = error_of(write(tmp_path, "r.toml", 'base = "nope.toml"\n'))
    assert err.key == "base" and "'nope.toml' not found" in err.message


def test_base_cycle_is_rejected(tmp_path):
    write(tmp_path, "a.toml", 'base = "b.toml"\n')
    b = write(tmp_path, "b.toml", 'base = "a.toml"\n')
    err = error_of(b)
    assert (
        err.key == "base" and "cycle" in err.message and "b.toml -> a.toml -> b.toml" in err.message
    )


def test_missing_recipe_file_is_named(tmp_path):
    err = error_of(tmp_path / "absent.toml")
    assert err.file.endswith("absent.toml") and "not found" in err.message


def test_malformed_override_is_rejected(tmp_path):
    path = write(tmp_path, "r.toml", "seed = 1\n")
    err = error_of(path, ["strategy.tkr"])
    assert err.file == "--set" and "KEY=VALUE" in err.message
    err = error_of(path, ["seed.x=1"])
    assert "seed is not a table" in err.message


def test_schedule_ratios_must_not_increase(tmp_path):
    text = '[strategy]\nname = "random"\n[strategy.queries]\nratios = [0.3, 0.5]\n'
    err = error_of(write(tmp_path, "r.toml", text))
    assert err.key == "strategy.queries.ratios" and "non-increasing" in err.message


def test_model_preset_expands_under_the_explicit_keys(tmp_path):
    path = write(tmp_path, "r.toml", '[model]\npreset = "tiny"\n[model.decoder]\nlayers = 2\n')
    r = load_recipe(path)
    tiny = DetectorConfig.preset("tiny")
    assert r.model.vit == tiny.vit and r.model.decoder.layers == 2
    assert r.model.decoder.dim == tiny.decoder.dim
    assert (r.data.image_height, r.data.image_width) == tiny.image_size


def test_unknown_model_preset_lists_the_valid_ones(tmp_path):
    err = error_of(write(tmp_path, "r.toml", '[model]\npreset = "vit-h"\n'))
    assert err.key == "model.preset" and "tiny, vit-b, vit-l" in err.message


def test_image_sizes_of_model_and_data_must_agree(tmp_path):
    text = '[model]\npreset = "tiny"\n[data]\nimage_height = 256\nimage_width = 704\n'
    err = error_of(write(tmp_path, "r.toml", text))
    assert "differs from model.image_size [128, 352]" in err.message


def test_shipped_recipes_are_valid():
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "recipes"
    recipes = [p for p in root.rglob("*.toml") if "grids" not in p.parts]
    assert recipes
    for path in recipes:
        load_recipe(path)


def test_init_checkpoint_is_resolved_against_the_recipe_file(tmp_path):
    path = write(tmp_path, "sub/r.toml", '[train]\ninit = "../ck/dense.pt"\n')
    r = load_recipe(path)
    assert r.train.init == str((tmp_path / "ck" / "dense.pt").resolve())
    r.write(tmp_path / "run" / "recipe.toml")
    assert load_recipe(tmp_path / "run" / "recipe.toml").train.init == r.train.init


def test_detection_range_must_have_each_minimum_below_its_maximum(tmp_path):
    text = '[model]\npreset = "tiny"\npc_range = [0.0, 0.0, 0.0, -1.0, 1.0, 1.0]\n'
    err = error_of(write(tmp_path, "r.toml", text))
    assert err.key == "model.pc_range" and "minimum below its maximum" in err.message


def test_the_detector_spec_carries_the_models_range():
    from sparsekit.model.detector import Detector

    cfg = DetectorConfig.preset("tiny")
    assert Detector(cfg).spec.pc_range == tuple(cfg.pc_range)


@pytest.mark.parametrize("key", ["init", "backbone_init"])
def test_init_is_relative_to_the_file_that_sets_it(tmp_path, key):
    write(tmp_path, "base/common.toml", f'[train]\n{key} = "weights/w.pt"\n')
    leaf = write(tmp_path, "leaf/r.toml", 'base = "../base/common.toml"\n')
    base_weights = str((tmp_path / "base" / "weights" / "w.pt").resolve())
    assert getattr(load_recipe(leaf).train, key) == base_weights
    own = write(
        tmp_path, "leaf/own.toml", f'base = "../base/common.toml"\n[train]\n{key} = "x.pt"\n'
    )
    assert getattr(load_recipe(own).train, key) == str((tmp_path / "leaf" / "x.pt").resolve())


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        (
            "tokens",
            "[5, 7]",
            "[5, 7] has a layer beyond the detector's 6 backbone blocks; use 0 .. 5",
        ),
        (
            "queries",
            "[1, 3]",
            "[1, 3] has a layer beyond the detector's 3 decoder layers; use 0 .. 2",
        ),
    ],
)
def test_sites_beyond_the_detector_fail_at_validation(tmp_path, key, value, message):
    path = write(tmp_path, "r.toml", '[model]\npreset = "tiny"\n[strategy]\nname = "random"\n')
    err = error_of(path, [f"strategy.{key}.layers={value}"])
    assert err.key == f"strategy.{key}.layers" and message in str(err)


def test_check_warns_where_a_recipe_copied_elsewhere_has_lost_its_init_checkpoint(cli, tmp_path):
    # The shipped tiny recipes set `init = "../../checkpoints/tiny-dense.pt"`: copied out of the
    # repository with only `base` made absolute, it points nowhere, which training alone found.
    shipped = Path(__file__).resolve().parents[2] / "recipes" / "tiny" / "store3d-1_2.toml"
    base = shipped.parent.parent / "base" / "tiny.toml"
    text = shipped.read_text(encoding="utf-8").replace('"../base/tiny.toml"', f'"{base}"')
    copy = tmp_path / "work" / "recipes" / "edge-1_2.toml"
    copy.parent.mkdir(parents=True)
    copy.write_text(text, encoding="utf-8")
    with pytest.warns(UserWarning) as caught:
        code, out, _ = cli("check", str(copy))
    assert code == 0 and 'name = "store3d"' in out
    assert [str(w.message) for w in caught] == [
        f"{copy}: train.init: {tmp_path / 'checkpoints' / 'tiny-dense.pt'} is no file (before "
        "train reads it); give the path of a checkpoint, relative to the recipe that sets it, or "
        "absolute"
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert cli("check", str(shipped))[0] == 0
