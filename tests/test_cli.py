"""The `splatkit` command: every sub-command has a --help; fit and render work on the tiny scene."""

import json

import pytest

from splatkit.cli import build_parser, main

COMMANDS = ["batch", "bench", "demo", "detect", "eval", "export", "fit", "register", "render", "stats", "sweep",
            "synth", "view"]


def test_every_command_is_registered_with_help(capsys):
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert sorted(sub.choices) == COMMANDS
    for name in COMMANDS:
        with pytest.raises(SystemExit) as exit_info:
            main([name, "--help"])
        assert exit_info.value.code == 0
        assert "usage: splatkit " + name in capsys.readouterr().out


def test_fit_then_render(tiny_suite, tmp_path, capsys):
    scene = tiny_suite / "Tiny" / "Instance_1"
    run = tmp_path / "fit"
    assert main(["fit", str(scene), "--out", str(run), "--iters", "60", "--quiet"]) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["n_held_out"] >= 1 and metrics["held_out"]["psnr"] > metrics["held_out_initial"]["psnr"]
    assert len(list((run / "renders").iterdir())) == metrics["n_held_out"]
    assert "held-out PSNR" in capsys.readouterr().out

    out = tmp_path / "renders"
    assert main(["render", str(run / "model.ply"), "--cameras", str(scene), "--out", str(out),
                 "--which", "inference"]) == 0
    assert len(list((out / "rgb").iterdir())) == 6


def test_render_rejects_a_missing_model(tiny_suite, tmp_path, capsys):
    assert main(["render", str(tmp_path / "none.ply"), "--cameras", str(tiny_suite / "Tiny" / "Instance_1"),
                 "--out", str(tmp_path / "o")]) == 1
    assert "no such PLY" in capsys.readouterr().err


def test_detect_options_reach_the_config(tmp_path):
    from splatkit.change import DetectConfig
    from splatkit.commands.detect import config_from_args

    def parsed(*flags):
        return config_from_args(build_parser().parse_args(["detect", "x", "--out", "o", *flags]))

    assert parsed() == DetectConfig()
    cfg = parsed("--ref-iters", "12", "--change-iterations", "7", "--no-aug", "--no-alpha", "--sh-degree-change", "2",
                 "--downscale", "2", "--max-gaussians", "none", "--camera-sharing", "single", "--feature-size", "224")
    assert (cfg.ref_iterations, cfg.change_iterations, cfg.augment, cfg.alpha_filter) == (12, 7, False, False)
    assert cfg.feature_size == 224
    assert (cfg.change_sh_degree, cfg.downscale, cfg.max_gaussians) == (2, 2.0, None)
    assert cfg.registration.camera_sharing == "single"
    # defaults < --config file < flags
    toml = tmp_path / "c.toml"
    toml.write_text('change_target = "continuous"\nref_iterations = 30\n[registration]\nmapper = "global"\n')
    cfg = parsed("--config", str(toml), "--ref-iters", "40")
    assert (cfg.change_target, cfg.ref_iterations, cfg.registration.mapper) == ("continuous", 40, "global")
    with pytest.raises(SystemExit):
        build_parser().parse_args(["detect", "x", "--out", "o", "--backend", "opengl"])


def test_print_config_round_trips(tmp_path, capsys):
    from splatkit.change import DetectConfig

    assert main(["detect", "--print-config", "--no-aug", "--max-gaussians", "1234", "--downscale", "3"]) == 0
    toml = tmp_path / "resolved.toml"
    toml.write_text(capsys.readouterr().out)
    cfg = DetectConfig.from_toml(toml)
    assert cfg == DetectConfig(augment=False, max_gaussians=1234, downscale=3.0)


@pytest.mark.parametrize("flags, option", [
    (["--ref-iters", "-5"], "ref_iterations"), (["--change-iters", "0"], "change_iterations"),
    (["--max-gaussians", "0"], "max_gaussians"), (["--downscale", "0"], "downscale"),
    (["--features", "resnet"], "features"), (["--masks", "xyz"], "masks"), (["--feature-size", "8"], "feature_size"),
    (["--features", "dinov2_vits14", "--feature-size", "230"], "multiple of 14"),
    (["--features", "dinov2_vits14"], "huggingface-cli download facebook/dinov2-small"),
])
def test_bad_options_fail_before_any_work(tiny_suite, tmp_path, capsys, monkeypatch, flags, option):
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "empty_hf_cache"))  # no DINOv2
    out = tmp_path / "run"
    assert main(["detect", str(tiny_suite / "Tiny" / "Instance_1"), "--out", str(out), *flags]) == 1
    assert option in capsys.readouterr().err
    assert not out.exists()


def test_unknown_config_field_is_named(tmp_path):
    from splatkit.change import DetectConfig
    from splatkit.errors import ConfigError

    toml = tmp_path / "c.toml"
    toml.write_text("ref_iteratons = 5\n")
    with pytest.raises(ConfigError, match="ref_iteratons"):
        DetectConfig.from_toml(toml)
