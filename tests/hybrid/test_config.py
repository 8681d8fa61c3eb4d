import tomllib

import pytest

from hybrid.config import ABLATIONS, ConfigError, config_from_dict, config_to_dict, make_config, to_toml
from hybrid.models import build_student, build_teacher, loss_weights
from learning.depth_net import DepthNet
from learning.losses import LossWeights
from learning.model import ModelSettings
from learning.teacher import AFTeacher, TeacherLossWeights

# The paper's training setting (Sec. 4.2, Eq. 14) and the choices DESIGN.md makes where it is silent, key by
# key: the `paper` preset must run the paper's method and nothing else.
PAPER = {
    "preset": "paper",
    "seed": 0,
    "model": {
        "num_bins": 96,
        "bin_spacing": "linear",
        "d_min_init": 10.0,
        "d_max_init": 150.0,
        "min_depth": 0.5,
        "max_depth": 300.0,
        "range_momentum": 0.99,  # Sec. 3.2
        "range_margin": 0.0,  # the range follows the student's own depth extremes
        "range_source": "student",
        "pretrained_path": "",  # the paper used ImageNet weights; none can be downloaded here (README)
        "cost_volume": True,
        "matching": "learned",  # ManyDepth's learned features
        "cost_aggregation": 1,
        "cost_normalisation": "none",
        "matching_stride": 4,
        "patch": "learnable",
        "num_keypoints": 1024,
        "patch_stride": 2,
        "correlation_window": 9,
        "cost_volume_chunk": 0,
        "translation_scale": 100.0,
        "pose_init": "random",
        "cost_volume_poses": "posenet",  # the paper: the PoseNet's poses
    },
    "loss": {
        "patch": 1.0,  # lambda_1 .. lambda_4 of Eq. 14
        "cross_teaching": 0.02,
        "self_teaching": 0.002,
        "smoothness": 1e-4,
        "scale_band": 0.0,  # not the paper's: off
        "scale_band_mm": [20.0, 80.0],
        "pose_prior": 0.0,  # not the paper's: off
        "pose_prior_in_photometric": False,
        "sparse_depth": 0.0,  # not the paper's: per-video adaptation only
        "consistency_mask": False,  # the paper's dense cross-teaching
        "light_falloff": 0.0,  # not the paper's: brightness constancy
        "specular_threshold": 0.0,  # not the paper's: highlights count as tissue
        "illumination": 0.0,  # not the paper's: shading is no depth cue
        "illumination_gamma": 2.2,
        "illumination_gamma_min": 0.0,  # the gamma is fixed
        "illumination_normals": True,  # unused while the term is off
    },
    "data": {
        "width": 320,  # input 320x256
        "height": 256,
        "num_lookup": 1,  # two frames in the cost volume during training
        "static_prob": 0.25,  # ManyDepth's static-camera and start-of-sequence augmentations
        "zero_cv_prob": 0.25,
        "color_aug": True,
        "frame_step_max": 1,
        "min_parallax": 0.0,  # the paper's t-1 lookup, not chosen by baseline
        "synth_frames": 40,
        "synth_sequences": 4,
    },
    "optim": {
        "lr": 1e-4,  # Adam (0.9, 0.99), batch 12, 20 epochs, lr 1e-4 x0.1 after 10
        "betas": [0.9, 0.99],
        "weight_decay": 0.0,
        "batch_size": 12,
        "epochs": 20,
        "max_steps": 0,
        "lr_step_epochs": 10,
        "lr_gamma": 0.1,
        "grad_clip": 0.0,
        "freeze_pose_range_step": 0,
    },
    "teacher": {  # AF-SfMLearner's own schedule and weights
        "flow_epochs": 10,
        "depth_epochs": 20,
        "flow_max_steps": 0,
        "depth_max_steps": 0,
        "lr": 1e-4,
        "batch_size": 12,
        "frame_step_max": 1,
        "flow_smoothness": 1e-3,
        "transform_constraint": 0.01,
        "transform_smoothness": 0.01,
        "disparity_smoothness": 1e-4,
        "scale_band": 0.0,
        "pose_source": "posenet",
        "pose_fit": 1.0,
        "illumination": 0.0,  # not AF-SfMLearner's: off
    },
    "log_every": 50,
    "checkpoint_every": 1000,
    "keep_last": 3,
}


def test_the_paper_preset_is_the_paper_key_by_key():
    assert config_to_dict(make_config("paper")) == PAPER


def test_config_defaults_are_the_constructors_defaults():
    """One set of defaults: a default config builds exactly the networks' own default settings."""
    cfg = make_config("paper")
    student = build_student(cfg)
    assert student.settings == ModelSettings()
    net = DepthNet()
    assert (net.min_depth, net.max_depth, net.num_bins) == (cfg.model.min_depth, cfg.model.max_depth, 96)
    r = net.cost_volume.depth_range
    assert (float(r.d_min), float(r.d_max)) == (cfg.model.d_min_init, cfg.model.d_max_init)
    teacher = AFTeacher()
    built = build_teacher(cfg)
    assert built.loss_weights == teacher.loss_weights == TeacherLossWeights()
    assert (teacher.min_depth, teacher.max_depth) == (built.min_depth, built.max_depth)
    assert loss_weights(cfg) == LossWeights()


def test_cpu_and_smoke_presets_differ_from_the_paper_only_where_said():
    cpu, smoke = make_config("cpu"), make_config("smoke")
    assert smoke.data.width < cpu.data.width < PAPER["data"]["width"]
    assert cpu.loss.scale_band == cpu.teacher.scale_band == 0.1 and cpu.teacher.pose_source == "two_view_drop"
    assert (
        cpu.loss.pose_prior == 1.0 and cpu.loss.pose_prior_in_photometric and cpu.loss.cross_teaching == 0.5
    )
    m = cpu.model
    assert (m.matching, m.cost_aggregation, m.cost_normalisation) == ("gradients", 7, "standardise")
    assert m.matching_stride == 4 and not cpu.loss.consistency_mask and m.range_source == "student"
    # docs/multi_frame.md 3d, 3e, 3i: highlights left out, the shading term with a free gamma, both stages
    assert cpu.loss.specular_threshold == 0.9 and cpu.loss.illumination == cpu.teacher.illumination == 0.05
    assert (cpu.loss.illumination_gamma, cpu.loss.illumination_gamma_min) == (2.2, 1.4)
    assert cpu.loss.light_falloff == 0.0  # measured, moved nothing, not in the preset


@pytest.mark.parametrize("row", sorted(ABLATIONS))
def test_ablation_rows_build_the_models_of_paper_tables_3_and_5(row):
    cfg = make_config("smoke", overrides=list(ABLATIONS[row]))
    model, weights = build_student(cfg), loss_weights(cfg)
    components = {
        "CV": model.settings.cost_volume,
        "LPM": model.settings.patch == "learnable",
        "CT": weights.cross_teaching > 0,
        "ST": weights.self_teaching > 0,
    }
    expected = {  # paper Table 3: the components of rows 1..5; Table 5 "PM": the fixed pattern
        "table3-1": (False, False, False, False),
        "table3-2": (True, False, False, False),
        "table3-3": (True, True, False, False),
        "table3-4": (True, True, True, False),
        "table3-5": (True, True, True, True),
        "table5-pm": (True, False, True, True),
    }[row]
    assert tuple(components.values()) == expected
    assert model.settings.patch == {"table3-1": "pixel", "table3-2": "pixel", "table5-pm": "fixed"}.get(
        row, "learnable"
    )


def test_file_overlay_then_overrides(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text("[loss]\nsmoothness = 0.001\nself_teaching = 0\n")
    cfg = make_config("cpu", path, ["optim.lr=3e-4", "model.patch=fixed", "optim.betas=(0.8, 0.9)"])
    assert cfg.loss.smoothness == 0.001 and cfg.loss.self_teaching == 0
    assert cfg.optim.lr == 3e-4 and cfg.model.patch == "fixed" and cfg.optim.betas == (0.8, 0.9)
    assert cfg.data.width == make_config("cpu").data.width  # untouched keys keep the preset


def test_toml_round_trip():
    cfg = make_config("smoke", overrides=["model.pretrained_path=/x/y.pth", "model.cost_volume=false"])
    again = config_from_dict(tomllib.loads(to_toml(cfg)))
    assert again == cfg


@pytest.mark.parametrize(
    "override, message",
    [
        ("loss.nonsense=1", "no such config key"),
        ("optim.batch_size=two", "expected an integer"),
        ("model.patch=best", "model.patch"),
        ("loss.cross_teaching=-1", ">= 0"),
        ("teacher.pose_source=two_view", "teacher.pose_source"),
        ("loss.pose_prior_in_photometric=true", "needs loss.pose_prior"),
        ("model.cost_volume_poses=two_view", "cost_volume_poses=two_view needs loss.pose_prior"),
        ("model.cost_volume_poses=colmap", "model.cost_volume_poses must be one of"),
        ("data.width=100", "multiples of 32"),
        ("lossweights", "key=value"),
        ("data.frame_step_max=0", "frame_step_max"),
        ("data.min_parallax=-0.5", "data.min_parallax is in pixels"),
        ("data.min_parallax=1", "nothing to choose"),  # the smoke preset steps 1 frame in both stages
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


def test_the_consistency_mask_without_a_scale_band_is_warned_about(caplog):
    with caplog.at_level("WARNING", logger="hybrid.config"):
        make_config("smoke", overrides=["loss.consistency_mask=true", "loss.scale_band=0"])
    assert "nothing holds the depth scale" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="hybrid.config"):
        make_config("smoke", overrides=["loss.consistency_mask=true"])  # the smoke preset's band is on
    assert "depth scale" not in caplog.text


def test_specular_threshold_is_an_image_value():
    assert make_config("smoke", overrides=["loss.specular_threshold=0.9"]).loss.specular_threshold == 0.9
    for bad in ("-0.1", "1.5"):
        with pytest.raises(ConfigError, match="specular_threshold"):
            make_config("smoke", overrides=[f"loss.specular_threshold={bad}"])


def test_the_illumination_term_needs_a_weight_and_a_display_gamma():
    cfg = make_config("smoke", overrides=["loss.illumination=0.05", "teacher.illumination=0.05"])
    assert cfg.loss.illumination == cfg.teacher.illumination == 0.05 and cfg.loss.illumination_gamma == 2.2
    for key, bad in (
        ("loss.illumination_gamma", "0.5"),
        ("loss.illumination_gamma_min", "0.3"),
        ("loss.illumination_gamma_min", "2.5"),  # above the gamma
        ("loss.illumination", "-1"),
        ("teacher.illumination", "-1"),
    ):
        with pytest.raises(ConfigError, match="illumination"):
            make_config("smoke", overrides=[f"{key}={bad}"])


def test_light_falloff_must_be_a_plausible_exponent():
    assert make_config("smoke", overrides=["loss.light_falloff=1.0"]).loss.light_falloff == 1.0
    for bad in ("-0.5", "10"):
        with pytest.raises(ConfigError, match="light_falloff"):
            make_config("smoke", overrides=[f"loss.light_falloff={bad}"])


def test_the_light_settings_reach_both_networks():
    from hybrid.models import build_student, build_teacher

    overrides = ["loss.specular_threshold=0.9", "loss.light_falloff=1.0", "loss.illumination_gamma_min=1.2"]
    cfg = make_config("smoke", overrides=overrides)
    student, teacher = build_student(cfg), build_teacher(cfg)
    assert student.settings.specular_threshold == 0.9 and student.settings.light_falloff == 1.0
    assert teacher.loss_weights.specular_threshold == 0.9 and teacher.loss_weights.light_falloff == 1.0
    assert student.settings.illumination_gamma_min == teacher.loss_weights.illumination_gamma_min == 1.2
    assert student.settings.illumination_normals and teacher.loss_weights.illumination_normals
    flat = make_config("smoke", overrides=["loss.illumination_normals=false"])
    assert not build_student(flat).settings.illumination_normals
    assert not build_teacher(flat).loss_weights.illumination_normals
