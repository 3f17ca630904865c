"""From a recipe to a detector with its strategy, optionally initialised from a checkpoint."""

from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import Any

import torch

from sparsekit import registry
from sparsekit.errors import PluginError, UserError, describe_error
from sparsekit.model.checkpoint import all_finite, load_eva02
from sparsekit.model.detector import Detector
from sparsekit.recipe import Recipe
from sparsekit.recipe.load import special_file
from sparsekit.recipe.validate import keyed_message
from sparsekit.sparsity import DetectorSpec

log = logging.getLogger(__name__)


def build_detector(recipe: Recipe) -> Detector:
    """The recipe's detector with the recipe's strategy at its sites."""
    torch.manual_seed(recipe.seed)
    try:
        dense = Detector(recipe.model)
    except (RuntimeError, MemoryError) as err:  # sizes within bounds whose product is not
        first = str(err).splitlines()[0] if str(err) else "no detail"
        raise UserError(
            f"the detector's weights do not fit in memory ({type(err).__name__}: {first}); "
            "use smaller widths, depths or query counts",
            file=recipe.source,
            key="model",
        ) from None
    cls = registry.get(recipe.strategy.name)
    try:
        strategy = cls(recipe.strategy, dense.spec)
    except ValueError as err:  # e.g. a site beyond the detector's layers
        key, message = keyed_message(err)
        where = f"strategy.{key}" if key else "strategy"
        refused = UserError(message, file=recipe.source, key=where)
        # Named where the value is written (a base, a --set), as the recipe check names it.
        raise recipe.named_where_written(refused) from None
    except Exception as err:  # a plugin that breaks on this detector: where, not a traceback
        name = recipe.strategy.name
        raise PluginError(
            f"strategy {name!r} failed to build on this detector: {describe_error(err)}; "
            f"`sparsekit check-plugin {name}` runs its conformance checks",
            file=recipe.source,
            key="strategy.name",
        ) from None
    dense.strategy = strategy
    return dense


def check_builds(recipe: Recipe) -> Detector:
    """Build the recipe's detector and strategy as training would, on the meta device (no
    weights allocated), so what only meeting the detector reveals (a site beyond its layers,
    ratios not one per site) is refused before any work starts; returns that (weightless)
    detector."""
    with torch.device("meta"):
        return build_detector(recipe)


def spec_of(recipe: Recipe) -> DetectorSpec:
    """The detector shape a recipe builds (for strategies and benchmarks)."""
    return build_detector(recipe).spec


_VALID_CHECKPOINT = (
    "give a checkpoint written by sparsekit train (or a state dict saved with torch.save)"
)


def read_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint written by `sparsekit train` (or a bare state dict), loaded safely."""
    if path.is_dir():
        raise UserError(
            "is a folder, not a checkpoint; give a .pt file (of a run folder: its final.pt)",
            file=str(path),
        )
    if not path.is_file():
        special = special_file(path)  # a FIFO: reading it would wait for a writer
        what = f"is {special}, not a file" if special else "checkpoint not found"
        raise UserError(f"{what}; give the path of a .pt file", file=str(path))
    # torch warns about a file it then refuses (a pickle of another protocol): its warnings
    # are shown only when the file loads, so that a refusal stays one line.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            data = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # torch raises many kinds for a corrupt file
            raise UserError(
                f"cannot read checkpoint ({type(err).__name__}); {_VALID_CHECKPOINT}",
                file=str(path),
            ) from None
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if not isinstance(data, dict):
        raise UserError(
            f"holds a {type(data).__name__}, not a checkpoint; {_VALID_CHECKPOINT}",
            file=str(path),
        )
    data = data if "model" in data else {"model": data}
    state = data["model"]
    if not isinstance(state, dict):
        raise UserError(
            f"holds a {type(state).__name__}, not a state dict; {_VALID_CHECKPOINT}",
            file=str(path),
            key="model",
        )
    bad = next((k for k in state if not isinstance(k, str)), None)
    if bad is not None:
        raise UserError(
            f"holds a key {bad!r} of type {type(bad).__name__}, not a parameter name; "
            f"{_VALID_CHECKPOINT}",
            file=str(path),
            key="model",
        )
    bad = next((k for k, v in state.items() if not isinstance(v, torch.Tensor)), None)
    if bad is not None:
        raise UserError(
            f"holds a {type(state[bad]).__name__}, not a tensor; {_VALID_CHECKPOINT}",
            file=str(path),
            key=str(bad),
        )
    bad = next((k for k, v in state.items() if v.layout != torch.strided), None)
    if bad is not None:
        raise UserError(
            f"holds a {state[bad].layout} tensor, not a dense one; {_VALID_CHECKPOINT}",
            file=str(path),
            key=bad,
        )
    bad = next((k for k, v in state.items() if v.is_meta), None)
    if bad is not None:
        raise UserError(
            f"holds a tensor without values (on the meta device); {_VALID_CHECKPOINT}",
            file=str(path),
            key=bad,
        )
    bad = next((k for k, v in state.items() if not all_finite(v)), None)
    if bad is not None:
        raise UserError(
            "holds NaN or infinite values (weights of a diverged run?); give a checkpoint of "
            "finite weights, e.g. an earlier one of the run",
            file=str(path),
            key=bad,
        )
    return data


def _kind(dtype: torch.dtype) -> str:
    """What a tensor's values are: bool, integer, floating or complex numbers."""
    if dtype == torch.bool:
        return "bool"
    if dtype.is_complex:
        return "complex"
    return "floating" if dtype.is_floating_point else "integer"


def load_backbone(detector: Detector, path: Path) -> set[str]:
    """Initialise the ViT from an EVA-02 checkpoint (`train.backbone_init`); returns the
    detector's names of the entries it provided (those `init_lr_scale` slows)."""
    report = load_eva02(detector.backbone, path)
    missing = set(report.missing)
    return {f"backbone.{k}" for k in detector.backbone.state_dict() if k not in missing}


def load_weights(detector: Detector, path: Path, *, trained: bool = False) -> set[str]:
    """Initialise from a checkpoint; returns the names of the entries it provided. A dense
    checkpoint has no strategy weights: those stay freshly initialised; any other missing or
    unexpected key is an error.

    Args:
        detector: the recipe's detector.
        path: the checkpoint.
        trained: the weights are used as trained (evaluation, pictures), not fine-tuned: some
            but not all of the strategy's weights are then an error, none of them a warning.
    """
    state = read_checkpoint(path)["model"]
    own = detector.state_dict()
    # The strategy's own mismatch first (its message names the recipe to use); its warning last,
    # once the detector's keys fit: another architecture's checkpoint is then one error line.
    untrained = strategy_weights_warning(detector, set(state), set(own), path) if trained else None
    for key, value in state.items():
        if key in own and tuple(own[key].shape) != tuple(value.shape):
            raise UserError(
                f"checkpoint shape {list(value.shape)} differs from the model's "
                f"{list(own[key].shape)}; use a checkpoint of the same [model] table",
                file=str(path),
                key=key,
            )
        if key in own and _kind(own[key].dtype) != _kind(value.dtype):
            raise UserError(
                f"checkpoint dtype {value.dtype} ({_kind(value.dtype)}) differs from the "
                f"model's {own[key].dtype} ({_kind(own[key].dtype)}); {_VALID_CHECKPOINT}",
                file=str(path),
                key=key,
            )
    result = detector.load_state_dict(state, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith("strategy.")]
    unexpected = [k for k in result.unexpected_keys if not k.startswith("strategy.")]
    if missing or unexpected:
        first = (missing or unexpected)[0]
        raise UserError(
            f"checkpoint does not fit this detector: {len(missing)} missing keys, "
            f"{len(unexpected)} unexpected (first: {first}); use a checkpoint of the same "
            "[model] table",
            file=str(path),
            key=first,
        )
    if untrained is not None:
        warnings.warn(untrained, stacklevel=2)
    fresh = [k for k in result.missing_keys if k.startswith("strategy.")]
    if fresh:
        log.info("%s: %d strategy parameters start fresh", path, len(fresh))
    return set(state) & set(own)


def strategy_weights_warning(
    detector: Detector, saved: set[str], own: set[str], path: Path
) -> str | None:
    """The warning `load_weights` gives where a checkpoint used as trained holds none of the
    recipe's strategy weights (a dense run's checkpoint, or another strategy's, under a learned
    strategy); None where it holds all of them. Some but not all is another configuration of
    the strategy, an error."""
    name = getattr(detector.strategy.config, "name", type(detector.strategy).__name__)
    mine = sorted(k for k in own if k.startswith("strategy."))
    lacking = [k for k in mine if k not in saved]
    if lacking and len(lacking) < len(mine):
        raise UserError(
            f"lacks {len(lacking)} of the {len(mine)} weights of the recipe's {name!r} strategy: "
            "it was trained with another configuration of it; use the recipe it was trained "
            "with (its run folder's recipe.toml)",
            file=str(path),
            key=lacking[0],
        )
    if not lacking:
        return None
    return (
        f"{path}: no weights for the {name!r} strategy's {len(mine)} tensors (a checkpoint "
        "of a dense run, or of another strategy); its scorers run untrained"
    )
