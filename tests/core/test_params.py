"""params.yaml's one strict reader: unknown keys, missing keys, wrong types and out-of-range values
stop every stage before any work, with one line naming the key, quoting the value and saying what
was expected; params.yaml itself passes unchanged."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.params import ParamsError
from pipeline.params import load_params
from pipeline.params import train as train_schema
from pipeline.params.all_sections import load_all_params
from tests.fixtures.project import REPO

RAW = yaml.safe_load((REPO / "params.yaml").read_text())


def write(tmp_path: Path, doc: dict) -> Path:
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def with_value(key: str, value) -> dict:
    """params.yaml with the dotted `key` set to `value` (a missing last part is added)."""
    doc = copy.deepcopy(RAW)
    *path, last = key.split(".")
    node = doc
    for part in path:
        node = node[part]
    node[last] = value
    return doc


def without(key: str) -> dict:
    doc = copy.deepcopy(RAW)
    *path, last = key.split(".")
    node = doc
    for part in path:
        node = node[part]
    del node[last]
    return doc


def test_params_yaml_passes_unchanged():
    checked = load_all_params(REPO / "params.yaml")
    assert json.loads(json.dumps(checked)) == json.loads(json.dumps(RAW))


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("train.lerning_rate", 1e-4, "train.lerning_rate: unknown key; expected one of backbone"),
        ("train.optimizer.weight_decy", 0.1, "train.optimizer.weight_decy: unknown key; did you mean weight_decay?"),
        ("trian", {}, "trian: unknown key; did you mean train?"),
        ("train.iterations", "abc", "train.iterations: 'abc' (a text): expected an integer >= 1"),
        ("train.iterations", 2.5, "train.iterations: 2.5 (a number): expected an integer >= 1"),
        ("train.iterations", True, "train.iterations: true: expected an integer >= 1"),
        ("train.iterations", None, "train.iterations: null: expected an integer >= 1"),
        ("train.iterations", 0, "train.iterations: 0 (an integer): expected an integer >= 1"),
        ("train.optimizer.lr", 0, "train.optimizer.lr: 0 (an integer): expected a number > 0"),
        ("train.input_size", [496, "272"], "train.input_size[1]: '272' (a text): expected an integer >= 32"),
        ("train.input_size", [496], "train.input_size: [496] (a list): expected a list of 2 values"),
        ("train.backbone", "vgg16", "train.backbone: 'vgg16' (a text): expected one of resnet10"),
        ("render.jpeg_quality", 101, "render.jpeg_quality: 101 (an integer): expected an integer >= 1 and <= 100"),
        ("render.light.elevation_deg", [80, 35], "render.light.elevation_deg: [80, 35] (a list): expected [low, high]"),
        ("shards.shuffle", "yes", "shards.shuffle: 'yes' (a text): expected true or false"),
        ("backgrounds.ids", ["bg00", "bg00"], "no duplicates"),
        ("etr.generator.class_weights.cube_purple", 3, "etr.generator.class_weights.cube_purple: unknown block class"),
        (
            "calibrate.known",
            {"K": [[1, 0, 0]], "dist": [0] * 5},
            "calibrate.known.K: [[1, 0, 0]] (a list): expected a list of 3",
        ),
        ("train.language.max_tokens", "x" * 5000, "(5,000 characters) (a text): expected an integer >= 1"),
        # the model config's rules across keys, in the params check (before any stage works)
        ("train.visuomotor.camera", False, "train.visuomotor.reach: 'cell': the cell head needs the camera"),
        ("train.language.heads", 3, "train.language.d_model: 128: must be divisible by heads=3"),
        ("train.anchors.sizes", [10, 20, 40, 80], "train.anchors.sizes: (10.0, 20.0, 40.0, 80.0): expected 3 sizes"),
        ("train.crop_jitter.scale", 0.7, "train.crop_jitter.scale: 0.7 (a number): expected a number >= 0 and <= 0.5"),
    ],
)
def test_bad_values_name_the_key_the_value_and_what_was_expected(tmp_path, key, value, message):
    with pytest.raises(ParamsError) as e:
        load_all_params(write(tmp_path, with_value(key, value)))
    line = str(e.value)
    assert message in line, line
    assert "\n" not in line and len(line) < 600
    assert line.startswith(str(tmp_path / "params.yaml"))


@pytest.mark.parametrize(
    "key", ["seed", "train.iterations", "train.optimizer", "render.noise.scale", "evaluate.device"]
)
def test_a_missing_key_is_an_error_not_a_default(tmp_path, key):
    with pytest.raises(ParamsError, match=f"{key}: missing key"):
        load_all_params(write(tmp_path, without(key)))


def test_a_stage_checks_only_its_own_sections(tmp_path):
    """A typo in `evaluate` does not stop `train` (its DVC params do not include it), but a typo
    in `train` does."""
    path = write(tmp_path, with_value("evaluate.lerning", 1))
    assert load_params(train_schema.SECTION, path=path)["train"]["iterations"] == RAW["train"]["iterations"]
    with pytest.raises(ParamsError, match="evaluate.lerning"):
        load_all_params(path)


def test_not_yaml_or_not_a_mapping_is_an_input_error(tmp_path):
    (tmp_path / "params.yaml").write_text("train: [unclosed\n")
    with pytest.raises(ParamsError.__mro__[1], match="line 2"):  # InputError, naming the place
        load_all_params(tmp_path / "params.yaml")
    (tmp_path / "params.yaml").write_text("- a list\n")
    with pytest.raises(ParamsError.__mro__[1], match="not a mapping"):
        load_all_params(tmp_path / "params.yaml")


def _paths(node, prefix=""):
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, f"{prefix}{k}" if not prefix else f"{prefix}.{k}")
    if prefix:
        yield prefix


PATHS = sorted(set(_paths(RAW)))
JUNK = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True),
    st.text(max_size=30),
    st.lists(st.integers(-5, 5), max_size=4),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(PATHS), value=JUNK)
def test_any_value_anywhere_passes_or_is_a_params_error(tmp_path, key, value):
    try:
        load_all_params(write(tmp_path, with_value(key, value)))
    except ParamsError as e:
        assert "\n" not in str(e) and len(str(e)) < 600


# each stage with a bad key in a section it reads: it stops at once, exit 1, one line, no traceback
STAGES = [
    ("etr", None, "etr.max_words"),
    ("backgrounds", None, "backgrounds.supersample"),
    ("calibrate", "bg00", "calibrate.min_views"),
    ("render", "bg00", "render.workers"),
    ("ik", None, "ik.workers"),
    ("shards", None, "shards.rows_per_file"),
    ("train", None, "train.iterations"),
    ("evaluate", None, "evaluate.batch_size"),
]


@pytest.mark.parametrize("stage, item, key", STAGES)
def test_every_stage_stops_on_bad_params_before_any_work(tmp_path, stage, item, key):
    """Each stage run as dvc.yaml runs it (its paths, its foreach item)."""
    from tests.fixtures.pipeline_repo import stage_args

    write(tmp_path, with_value(key, "abc"))
    r = subprocess.run(
        [sys.executable, "-m", f"pipeline.{stage}", *stage_args(stage, item)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
    )
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert (
        lines[-1]
        == f"[{stage}] params.yaml: {key}: 'abc' (a text): expected an integer >= " + lines[-1].split(">= ")[-1]
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["params.yaml"]  # nothing was written


def test_the_classes_that_stages_build_from_params_have_no_defaults():
    """One source for every default: a field with a default here could drift from params.yaml
    (Board's origin, the JPEG quality and max_tokens once did)."""
    import dataclasses

    from core.board import Board
    from core.noise import NoiseRanges
    from datagen.backgrounds import Sensor
    from datagen.etr.generator import GeneratorParams
    from datagen.ik import IKParams, IKSettings
    from datagen.render import LightRanges, RenderConfig
    from datagen.shards.config import ShardParams
    from evaluation.params import EvalParams
    from model.training import TrainParams

    constants = {("RenderConfig", "output_size")}  # the paper's image size, not a param
    for cls in (
        Board,
        NoiseRanges,
        LightRanges,
        RenderConfig,
        Sensor,
        IKSettings,
        IKParams,
        GeneratorParams,
        EvalParams,
        TrainParams,
        ShardParams,
    ):
        with_default = [
            f.name
            for f in dataclasses.fields(cls)
            if (f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING)
            and (cls.__name__, f.name) not in constants
        ]
        assert with_default == [], f"{cls.__name__}: {with_default}"


def test_the_model_config_from_params_uses_no_default():
    """config_from_params takes every value from params.yaml: a key missing there is a KeyError,
    never ModelConfig's default."""
    from model.config import config_from_params

    train = copy.deepcopy(RAW["train"])
    del train["language"]["max_tokens"]
    with pytest.raises(KeyError, match="max_tokens"):
        config_from_params(train, vocab_size=10, image_size=(990, 540), board=RAW["backgrounds"]["board"])
    cfg = config_from_params(RAW["train"], vocab_size=10, image_size=(990, 540), board=RAW["backgrounds"]["board"])
    assert cfg.language.max_tokens == RAW["train"]["language"]["max_tokens"]
    assert cfg.fpn_channels == RAW["train"]["fpn_channels"]


def test_floats_are_read_as_dvc_writes_them(tmp_path):
    """`dvc exp run -S train.optimizer.lr=1e-05` writes 1e-05 (YAML 1.2, ruamel.yaml): a number
    here too, where YAML 1.1 (PyYAML) would read a text."""
    text = (REPO / "params.yaml").read_text().replace("lr: 2.0e-4", "lr: 1e-05").replace("eps: 1.0e-8", "eps: 1E-9")
    assert "lr: 1e-05" in text and "eps: 1E-9" in text
    (tmp_path / "params.yaml").write_text(text)
    opt = load_params(train_schema.SECTION, path=tmp_path / "params.yaml")["train"]["optimizer"]
    assert opt["lr"] == 1e-05 and opt["eps"] == 1e-9


def test_the_patch_stem_trains_from_random_weights(tmp_path):
    doc = with_value("train.stem", "patch")
    assert load_all_params(write(tmp_path, doc))["train"]["stem"] == "patch"
    doc["train"]["pretrained"] = "imagenet_resnet10.pth"
    with pytest.raises(ParamsError, match=r"train.stem: 'patch': torchvision's pretrained weights are the resnet"):
        load_all_params(write(tmp_path, doc))
    with pytest.raises(ParamsError, match=r"train.stem: 'conv'"):
        load_all_params(write(tmp_path, with_value("train.stem", "conv")))


def test_a_narrower_resnet_trains_from_random_weights(tmp_path):
    assert load_all_params(write(tmp_path, with_value("train.width", 32)))["train"]["width"] == 32
    doc = with_value("train.width", 32)
    doc["train"]["pretrained"] = "imagenet_resnet10.pth"
    with pytest.raises(ParamsError, match=r"train.width: 32: torchvision's pretrained weights are 64 channels"):
        load_all_params(write(tmp_path, doc))
    doc = with_value("train.width", 32)
    doc["train"]["backbone"] = "mobilenet_v2"
    doc["train"]["norm"] = "batch"
    with pytest.raises(ParamsError, match=r"train.width: 32: the width is a ResNet's"):
        load_all_params(write(tmp_path, doc))
    with pytest.raises(ParamsError, match=r"train.width: 4"):
        load_all_params(write(tmp_path, with_value("train.width", 4)))


def test_crop_jitter_needs_the_board_crop(tmp_path):
    doc = with_value("train.crop_jitter.shift", 0.1)
    doc["train"]["frame"] = "image"
    doc["train"]["crop_outline"] = False
    with pytest.raises(
        ParamsError, match=r"train.crop_jitter: .*'shift': 0.1.*: the jitter is the board crop's: frame board"
    ):
        load_all_params(write(tmp_path, doc))
    doc["train"]["crop_jitter"]["shift"] = 0.0
    assert load_all_params(write(tmp_path, doc))["train"]["crop_jitter"] == {"scale": 0.0, "shift": 0.0}
