"""Every fact and default is defined once: the core owns it and exports it through ``_core``; the
Python modules, the CLI (and its ``--help``), and the trainer take it from there."""

from __future__ import annotations

import inspect
import re

import pytest

import fnav_data
from fnav_data import _core, cli, features, pixels, synthetic, text
from fnav_data.features import encoders


def subcommand(name: str):
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return sub.choices[name]


def cli_defaults(name: str) -> dict:
    return {a.dest: a.default for a in subcommand(name)._actions if a.dest != "help"}


def defaults(fn) -> dict:
    return {k: p.default for k, p in inspect.signature(fn).parameters.items() if p.default is not p.empty}


def help_text(name: str) -> str:
    return " ".join(subcommand(name).format_help().split())


def test_build_shards_cli_defaults_are_the_library_defaults_and_help_shows_them():
    got, lib = cli_defaults("build-shards"), defaults(fnav_data.build_shards)
    assert got["workers"] == lib["workers"] == _core.DEFAULT_WORKERS
    assert got["shard_size"] == lib["shard_bytes"] == _core.DEFAULT_SHARD_BYTES
    assert got["max_history"] == lib["max_history"] == _core.DEFAULT_MAX_HISTORY
    assert got["on_error"] == lib["on_error"] == _core.DEFAULT_ON_ERROR
    assert tuple(next(a for a in subcommand("build-shards")._actions if a.dest == "on_error").choices) == \
        _core.ON_ERROR_CHOICES
    shown = help_text("build-shards")
    assert f"default {_core.DEFAULT_MAX_HISTORY}," in shown
    assert f"default {_core.DEFAULT_SHARD_BYTES >> 30}G" in shown
    assert f"(default {_core.DEFAULT_ON_ERROR})" in shown
    assert f"default {_core.DEFAULT_WORKERS}:" in shown
    assert f"(default {_core.DEFAULT_RXR_LANGUAGES})" in shown


def test_encode_features_cli_defaults_are_the_library_defaults_and_help_shows_them():
    got, lib = cli_defaults("encode-features"), defaults(features.encode_features)
    assert got["batch"] == lib["batch"] == features.DEFAULT_ENCODE_BATCH
    assert got["block_frames"] == lib["block_frames"] == _core.DEFAULT_BLOCK_FRAMES
    assert got["threads"] == lib["threads"] == _core.DEFAULT_POOL_THREADS
    assert got["device"] == defaults(encoders.resolve)["device"] == encoders.DEFAULT_DEVICE
    shown = help_text("encode-features")
    for value in (features.DEFAULT_ENCODE_BATCH, _core.DEFAULT_BLOCK_FRAMES, encoders.DEFAULT_DEVICE):
        assert f"default {value}" in shown, value


def test_feature_stats_cli_defaults_are_the_library_defaults_and_help_shows_them():
    got, lib = cli_defaults("feature-stats"), defaults(features.feature_stats)
    assert got["eps"] == lib["eps"] == _core.DEFAULT_STATS_EPS
    assert got["threads"] == lib["threads"] == _core.DEFAULT_STATS_THREADS
    shown = help_text("feature-stats")
    assert f"(default {_core.DEFAULT_STATS_EPS})" in shown
    assert f"default {_core.DEFAULT_STATS_THREADS}:" in shown


def test_pixel_defaults_come_from_the_core():
    got = defaults(pixels.process_images)
    assert got["patch_size"] == _core.PATCH_SIZE == 16
    assert got["temporal_patch_size"] == _core.TEMPORAL_PATCH_SIZE == 2
    assert got["merge_size"] == _core.MERGE_SIZE == 2
    assert (got["min_pixels"], got["max_pixels"]) == (_core.QWEN3_VL_MIN_PIXELS, _core.QWEN3_VL_MAX_PIXELS)
    assert tuple(got["image_mean"]) == _core.IMAGE_MEAN and tuple(got["image_std"]) == _core.IMAGE_STD
    assert got["qwen_source"] == _core.DEFAULT_QWEN_SOURCE and got["vggt_width"] == _core.VGGT_WIDTH
    assert defaults(pixels.smart_resize)["factor"] == _core.PATCH_SIZE * _core.MERGE_SIZE
    torch = pytest.importorskip("torch")  # noqa: F841
    from fnav_data.loader import FutureNavDataset

    ds = defaults(FutureNavDataset.__init__)
    assert ds["vggt_width"] == _core.VGGT_WIDTH and ds["qwen_source"] == _core.DEFAULT_QWEN_SOURCE
    assert (ds["min_pixels"], ds["max_pixels"]) == (_core.QWEN3_VL_MIN_PIXELS, _core.QWEN3_VL_MAX_PIXELS)


def test_actions_and_prompt_are_the_cores():
    assert _core.ACTION_NAMES == ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")
    ids = (_core.STOP, _core.MOVE_FORWARD, _core.TURN_LEFT, _core.TURN_RIGHT)
    assert [_core.ACTION_NAMES[i] for i in ids] == list(_core.ACTION_NAMES)
    assert not hasattr(text, "ACTIONS") and not hasattr(text, "DEFAULT_USER_TEMPLATE"), "one name per fact: the core's"
    assert fnav_data.ACTION_NAMES is _core.ACTION_NAMES
    assert defaults(text.image_token_counts)["merge_size"] == _core.MERGE_SIZE
    assert defaults(synthetic.history_indices)["max_history"] == _core.DEFAULT_MAX_HISTORY


def test_the_trainer_takes_the_cores_facts():
    from fnav_train import actions
    from fnav_train.model import batch, objectives
    from fnav_train.model.spatial.registry import VGGTFeatureEncoder
    from fnav_train.run.schema import DataConfig
    from fnav_data.loader import BATCH_KEYS, OPTIONAL_BATCH_KEYS

    assert actions.ACTION_NAMES is _core.ACTION_NAMES
    assert (actions.STOP, actions.MOVE_FORWARD, actions.TURN_LEFT, actions.TURN_RIGHT) == (
        _core.STOP, _core.MOVE_FORWARD, _core.TURN_LEFT, _core.TURN_RIGHT)
    assert objectives.NO_PREVIOUS_ACTION is _core.NO_PREVIOUS_ACTION
    assert batch.IGNORE_INDEX is text.IGNORE_INDEX
    assert batch.BATCH_KEYS is BATCH_KEYS and batch.OPTIONAL_BATCH_KEYS is OPTIONAL_BATCH_KEYS, "the loader's keys"
    assert VGGTFeatureEncoder.vggt_width == _core.VGGT_WIDTH
    data = DataConfig()
    assert (data.vggt_width, data.qwen_source, data.min_pixels, data.max_pixels) == (
        _core.VGGT_WIDTH, _core.DEFAULT_QWEN_SOURCE, _core.QWEN3_VL_MIN_PIXELS, _core.QWEN3_VL_MAX_PIXELS)


#: Facts with one home, and the names they go by; no module of either package (at any depth: in a
#: function, a class, a tuple of targets) assigns one of these names a literal.
FACT_NAMES = {"ACTION_NAMES", "ACTIONS", "STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT", "IGNORE_INDEX",
              "NO_PREVIOUS_ACTION", "RELEASED_WIDTH", "VGGT_WIDTH", "VGGT_MULTIPLE", "PATCH_SIZE", "MERGE_SIZE",
              "DEFAULT_MAX_HISTORY", "MAX_HISTORY", "DEFAULT_PROMPT", "DEFAULT_QWEN_SOURCE", "FORWARD_STEP_M",
              "TURN_ANGLE_DEG", "TURN_DEG", "GOAL_RADIUS_M", "SUCCESS_DISTANCE_M"}
#: The facts whose home is a Python module (the core does not know them): that module alone.
PYTHON_HOMES = {"IGNORE_INDEX": ("text", "chat.py"), "GOAL_RADIUS_M": ("fnav_data", "conventions.py")}


def _package_files():
    import pathlib

    import fnav_train  # installed with the suite: a missing trainer fails here, not skips

    for package in (fnav_data, fnav_train):
        yield from sorted(pathlib.Path(package.__file__).parent.rglob("*.py"))


def _is_literal(node) -> bool:
    import ast

    if isinstance(node, ast.Constant):
        return True
    if isinstance(node, ast.UnaryOp):
        return _is_literal(node.operand)
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        return bool(node.elts) and all(_is_literal(element) for element in node.elts)
    return False


def test_no_module_defines_a_fact_of_another_home():
    import ast

    found = []
    for path in _package_files():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Assign):
                pairs = []
                for target in node.targets:
                    if isinstance(target, ast.Tuple) and isinstance(node.value, ast.Tuple):
                        pairs += list(zip(target.elts, node.value.elts))
                    else:
                        pairs.append((target, node.value))
            elif isinstance(node, ast.AnnAssign) and node.value is not None:
                pairs = [(node.target, node.value)]
            else:
                continue
            for target, value in pairs:
                home = PYTHON_HOMES.get(getattr(target, "id", None))
                if home is not None and path.parts[-2:] == home:
                    continue
                if isinstance(target, ast.Name) and target.id in FACT_NAMES and _is_literal(value):
                    found.append(f"{path}:{node.lineno}: {target.id} = {ast.unparse(value)}")
    assert not found, "a fact defined away from its home:\n" + "\n".join(found)


def test_no_layer_writes_a_core_default_as_a_literal():
    """The defaults the core exports appear as literals nowhere in the Python package, except where
    a value is documented for people (docstrings and comments are fine: they are not read)."""

    literals = {"644", "65_536", "65536", "16_777_216", "16777216"}  # values no other setting shares
    allowed = {"_core.pyi"}
    found = []
    for path in _package_files():
        if path.name in allowed:
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if re.search(r'"[^"]*"', code):
                code = re.sub(r'"[^"]*"', '""', code)
            for literal in literals:
                if re.search(rf"(?<![\w.]){re.escape(literal)}(?![\w])", code) and "=" in code:
                    found.append(f"{path.name}:{n}: {line.strip()}")
    assert not found, "\n".join(found)
