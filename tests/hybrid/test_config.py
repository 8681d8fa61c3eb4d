import tomllib

import pytest

from hybrid.config import ConfigError, config_from_dict, make_config, to_toml


def test_presets_and_paper_values():
    cfg = make_config("paper")
    assert (cfg.data.width, cfg.data.height, cfg.optim.batch_size, cfg.optim.epochs) == (320, 256, 12, 20)
    assert cfg.optim.betas == (0.9, 0.99) and cfg.optim.lr == 1e-4 and cfg.optim.lr_step_epochs == 10
    assert (cfg.loss.patch, cfg.loss.cross_teaching, cfg.loss.self_teaching, cfg.loss.smoothness) == (
        1.0,
        0.02,
        0.002,
        1e-4,
    )
    assert make_config("smoke").data.width < make_config("cpu").data.width <= cfg.data.width


def test_file_overlay_then_overrides(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text("[loss]\nsmoothness = 0.001\n[ablation]\nself_teaching = false\n")
    cfg = make_config("cpu", path, ["optim.lr=3e-4", "ablation.patch=fixed", "optim.betas=(0.8, 0.9)"])
    assert cfg.loss.smoothness == 0.001 and not cfg.ablation.self_teaching
    assert cfg.optim.lr == 3e-4 and cfg.ablation.patch == "fixed" and cfg.optim.betas == (0.8, 0.9)
    assert cfg.data.width == make_config("cpu").data.width  # untouched keys keep the preset


def test_toml_round_trip():
    cfg = make_config("smoke", overrides=["model.pretrained_path=/x/y.pth", "ablation.cost_volume=false"])
    again = config_from_dict(tomllib.loads(to_toml(cfg)))
    assert again == cfg


@pytest.mark.parametrize(
    "override, message",
    [
        ("loss.nonsense=1", "no such config key"),
        ("optim.batch_size=two", "expected an integer"),
        ("ablation.patch=best", "ablation.patch"),
        ("data.width=100", "multiples of 32"),
        ("lossweights", "key=value"),
        ("data.frame_step_max=0", "frame_step_max"),
        ("loss.scale_band_mm=(80, 20)", "scale_band_mm"),
    ],
)
def test_bad_overrides_are_clear(override, message):
    with pytest.raises(ConfigError, match=message):
        make_config("smoke", overrides=[override])


def test_bad_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        make_config("smoke", tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[loss\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        make_config("smoke", bad)
