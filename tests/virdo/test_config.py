"""VIRDO's configuration: the presets' values, overrides of nested fields, validation, JSON form."""

import dataclasses
import json

import pytest

from ssd_jax.virdo import PRESETS
from ssd_jax.virdo import config as configs
from ssd_jax.virdo.config import MainConfig, PretrainConfig, RenderConfig, VirdoConfig


def test_paper_is_virdos_public_code():
    config = configs.preset("paper")
    pretrain, main, render = config.pretrain, config.main, config.render
    assert (pretrain.object_code_size, pretrain.sdf_hidden) == (6, 256)
    assert pretrain.sdf_hidden_layers == 2
    assert (pretrain.hyper_hidden, pretrain.last_layer_scale) == (256, 1e-2)
    assert (pretrain.k_sdf, pretrain.k_inter, pretrain.sdf_clip) == (6e6, 3e4, 0.3)
    assert (pretrain.k_normal, pretrain.k_hypo, pretrain.k_emb) == (50.0, 1e2, 1e2)
    assert (pretrain.epochs, pretrain.lr, pretrain.points_per_step) == (10_000, 1e-4, None)
    assert (pretrain.stop_chamfer, pretrain.validate_every, pretrain.validate_resolution) == (
        1e-3, 500, 300)
    assert (main.contact_code_size, main.force_code_size) == (4, 12)
    assert (main.stn_point_widths, main.stn_head_widths, main.pointnet_widths) == (
        (64, 128, 1024), (512, 256), (64, 128, 64))
    assert (main.deform_hidden, main.deform_hidden_layers, main.hyper_hidden) == (256, 1, 256)
    assert (main.k_cd, main.epochs, main.lr, main.points_per_step) == (5e4, 4_000, 5e-5, None)
    assert (render.resolution, render.chunk, render.keep_largest_component, render.narrow_band) == (
        256, 65_536, False, False)
    for stage in (pretrain, main):
        assert (stage.checkpoint_every, stage.log_every) == (1000, 1)
    assert config.seed == 0 and config.epochs == 14_000


def test_cpu_and_smoke_change_only_their_documented_fields():
    paper = configs.preset("paper")
    cpu = configs.preset("cpu")
    assert cpu == dataclasses.replace(
        paper, preset="cpu",
        pretrain=dataclasses.replace(paper.pretrain, k_sdf=3e3, epochs=600, points_per_step=2048,
                                     stop_chamfer=None, checkpoint_every=600),
        main=dataclasses.replace(paper.main, epochs=10, points_per_step=2048, checkpoint_every=600),
        render=dataclasses.replace(paper.render, resolution=128, narrow_band=True),
    )
    smoke = configs.preset("smoke")
    assert smoke == dataclasses.replace(
        paper, preset="smoke",
        pretrain=dataclasses.replace(paper.pretrain, sdf_hidden=32, hyper_hidden=16, epochs=2,
                                     points_per_step=256, stop_chamfer=None, checkpoint_every=10),
        main=dataclasses.replace(paper.main, deform_hidden=32, hyper_hidden=16, epochs=1,
                                 points_per_step=256, checkpoint_every=10),
        render=dataclasses.replace(paper.render, resolution=24),
    )
    assert PRESETS == ("paper", "cpu", "smoke")


def test_overrides_of_top_level_and_nested_fields():
    config = configs.preset("cpu", seed=7, pretrain={"epochs": 5}, render={"resolution": 32})
    assert config.seed == 7 and config.preset == "cpu"
    assert config.pretrain.epochs == 5 and config.pretrain.k_sdf == 3e3  # the rest kept
    assert config.render.resolution == 32 and config.render.narrow_band
    main = MainConfig(epochs=3)
    assert configs.preset("cpu", main=main).main is main
    with pytest.raises(ValueError, match="no field"):
        configs.preset("cpu", pretrain_epochs=5)
    with pytest.raises(TypeError):
        configs.preset("cpu", pretrain={"no_such_field": 1})
    with pytest.raises(ValueError, match="unknown VIRDO preset"):
        configs.preset("fast")


@pytest.mark.parametrize("make", [
    lambda: PretrainConfig(epochs=-1),
    lambda: PretrainConfig(points_per_step=0),
    lambda: PretrainConfig(sdf_clip=0.0),
    lambda: PretrainConfig(validate_resolution=1),
    lambda: MainConfig(stn_head_widths=()),
    lambda: MainConfig(deform_hidden=0),
    lambda: MainConfig(lr=-1e-4),
    lambda: RenderConfig(resolution=1),
    lambda: RenderConfig(narrow_band="yes"),
    lambda: VirdoConfig(seed=-1),
    lambda: VirdoConfig(pretrain={"epochs": 3}),
])
def test_every_config_validates_itself(make):
    with pytest.raises(ValueError):
        make()


def test_the_json_form_reads_back_to_the_same_config():
    config = configs.preset("smoke", seed=3, main={"stn_point_widths": (8, 16, 32)})
    text = json.dumps(configs.to_dict(config))
    assert configs.from_dict(json.loads(text)) == config
    with pytest.raises(ValueError, match="unknown"):
        configs.from_dict({**configs.to_dict(config), "extra": 1})
