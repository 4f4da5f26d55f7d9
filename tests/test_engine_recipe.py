"""One recipe: ``train_recipe`` is the steps done by hand, ``ModelArgs`` refuses what the data
decides, and ``uni6d train`` has one option per ``TrainConfig`` field."""

from dataclasses import fields

import pytest
import torch

from uni6d_tv.cli import build_parser
from uni6d_tv.cli.train import _config_from_args
from uni6d_tv.datasets import BOPDataset
from uni6d_tv.engine import ModelArgs, Recipe, TrainConfig, fit, model_spec_for, train_recipe
from uni6d_tv.frame import ChannelConfig
from uni6d_tv.synth.generate import generate_dataset
from uni6d_tv.synth.objects import procedural_objects

# a Uni6D small enough for a CPU step in about a second
SMALL_MODEL = {
    "weights_backbone": None, "min_size": 48, "max_size": 64, "fpn_channels": 16, "representation_size": 32,
    "mask_head_layers": [16], "rpn_pre_nms_top_n_train": 50, "rpn_post_nms_top_n_train": 20,
    "rpn_pre_nms_top_n_test": 20, "rpn_post_nms_top_n_test": 10, "rpn_batch_size_per_image": 16,
    "box_batch_size_per_image": 8, "box_detections_per_img": 4,
}  # fmt: skip


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("recipe") / "data"
    generate_dataset(root, num_images=2, size=(64, 48), objects=procedural_objects()[:2], seed=0, workers=1,
                     split="train_synt", save_clean_depth=False, progress=False)  # fmt: skip
    data = BOPDataset(root, "train_synt")
    channels = ChannelConfig.from_frames((data[i][0] for i in range(len(data))), "rgbd+uv", reference_size=(64, 48))
    return data, channels


def test_train_recipe_equals_the_steps_by_hand(scenes, tmp_path):
    data, channels = scenes
    config = TrainConfig(epochs=1, batch_size=2, max_iters=1, amp=False, device="cpu", progress=False, seed=3)
    recipe = Recipe(ModelArgs("uni6d_resnet18_fpn", num_model_points=32, kwargs=SMALL_MODEL), config)
    run = train_recipe(recipe, data, out_dir=tmp_path / "recipe", channels=channels)

    spec = model_spec_for(data, "uni6d_resnet18_fpn", channels=channels, num_model_points=32, **SMALL_MODEL)
    torch.manual_seed(3)
    model = spec.build()
    result = fit(model, data, config, out_dir=tmp_path / "by_hand", model_spec=spec)

    assert run.spec.differences(spec) == [] and run.fit.global_step == result.global_step == 1
    mine, theirs = run.model.state_dict(), model.state_dict()
    assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)
    # and the stored checkpoint rebuilds the same model
    assert torch.load(run.fit.checkpoint, weights_only=True)["model_spec"] is not None


def test_train_recipe_needs_channels_or_a_spec(scenes, tmp_path):
    data, _ = scenes
    with pytest.raises(ValueError, match="measured channels"):
        train_recipe(Recipe(), data, out_dir=tmp_path)
    assert not any(tmp_path.iterdir())


def test_model_args_refuse_what_the_data_decides():
    with pytest.raises(ValueError, match=r"\['num_classes', 'object_points'\].*dataset"):
        ModelArgs("uni6d_resnet18_fpn", kwargs={"num_classes": 3, "object_points": None})
    with pytest.raises(TypeError, match="mapping"):
        ModelArgs("uni6d_resnet18_fpn", kwargs=[("fpn_channels", 64)])
    with pytest.raises(TypeError, match="Recipe.train must be a TrainConfig"):
        Recipe(train={"epochs": 2})
    args = ModelArgs("uni6d_resnet18_fpn", kwargs={"fpn_channels": 64})
    assert args.replace_kwargs(fpn_channels=32).kwargs == {"fpn_channels": 32} and args.kwargs == {"fpn_channels": 64}


# every TrainConfig field, set on the command line to a value other than its default
_NON_DEFAULTS = {
    "epochs": ("3", 3), "batch_size": ("5", 5), "workers": ("1", 1), "optimizer": ("adamw", "adamw"),
    "lr": ("0.5", 0.5), "momentum": ("0.5", 0.5), "weight_decay": ("0.5", 0.5), "warmup_epochs": ("2", 2.0),
    "warmup_factor": ("0.5", 0.5), "lr_milestones": (["1", "2"], (1.0, 2.0)), "lr_gamma": ("0.5", 0.5),
    "rt_weights": (["1", "2"], (1.0, 2.0)), "rt_weight_milestones": (["0", "1"], (0.0, 1.0)),
    "schedule_epochs": ("3", 3), "aspect_ratio_group_factor": ("2", 2), "amp": (None, False),
    "grad_clip_norm": ("2", 2.0), "seed": ("9", 9), "device": ("cpu", "cpu"), "checkpoint_every_iters": ("4", 4),
    "eval_every_epochs": ("2", 2), "log_every_iters": ("3", 3), "max_iters": ("7", 7), "progress": (None, False),
    "find_unused_parameters": (None, True),
}  # fmt: skip
_OPTION_NAMES = {"checkpoint_every_iters": "--checkpoint-every", "eval_every_epochs": "--eval-every",
                 "log_every_iters": "--log-every", "amp": "--no-amp", "progress": "--no-progress"}  # fmt: skip


def test_every_train_config_field_is_an_option_of_uni6d_train():
    assert set(_NON_DEFAULTS) == {f.name for f in fields(TrainConfig)}
    parser = build_parser()
    base = ["train", "--data", "d", "--out", "o"]
    assert _config_from_args(parser.parse_args(base), {}) == TrainConfig()  # the defaults are the class's
    argv = list(base)
    for name, (text, _) in _NON_DEFAULTS.items():
        argv.append(_OPTION_NAMES.get(name, "--" + name.replace("_", "-")))
        argv.extend([] if text is None else [text] if isinstance(text, str) else text)
    config = _config_from_args(parser.parse_args(argv), {})
    assert config.to_dict() == TrainConfig(**{k: value for k, (_, value) in _NON_DEFAULTS.items()}).to_dict()
    # given options win over the base (a --config file or the resumed run's recipe)
    assert _config_from_args(parser.parse_args([*base, "--lr", "0.25"]), {"lr": 0.5, "epochs": 2}).epochs == 2
    assert _config_from_args(parser.parse_args([*base, "--lr", "0.25"]), {"lr": 0.5}).lr == 0.25


def test_train_help_reads_each_option_from_the_config():
    text = build_parser()._subparsers._group_actions[0].choices["train"].format_help()
    assert "--lr X" in text and "peak learning rate for the whole batch" in text and "(default 0.0075)" in text
    assert "--optimizer {sgd,adamw}" in text and "--no-amp" in text and "--checkpoint-every N" in text
