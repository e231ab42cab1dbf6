"""The `splatkit` command: every sub-command has a --help; fit and render work on the tiny scene."""

import json

import pytest

from splatkit.cli import build_parser, main

COMMANDS = ["bench", "demo", "detect", "eval", "export", "fit", "register", "render", "stats", "synth"]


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


def test_detect_options_reach_the_config():
    from splatkit.change import DetectConfig
    from splatkit.commands.detect import config_from_args

    args = build_parser().parse_args(["detect", "x", "--out", "o", "--change-target", "continuous",
                                      "--init-points", "interpolated", "--no-aug"])
    cfg = config_from_args(args)
    assert (cfg.change_target, cfg.init_points, cfg.augment) == ("continuous", "interpolated", False)
    default = config_from_args(build_parser().parse_args(["detect", "x", "--out", "o"]))
    assert default == DetectConfig()
    flipped = config_from_args(build_parser().parse_args(
        ["detect", "x", "--out", "o", "--change-schedule", "restart" if default.change_schedule == "continue"
         else "continue", "--no-hull-seeds" if default.hull_seeds else "--hull-seeds"]))
    assert flipped.change_schedule != default.change_schedule and flipped.hull_seeds != default.hull_seeds
    with pytest.raises(SystemExit):
        build_parser().parse_args(["detect", "x", "--out", "o", "--change-target", "soft"])
