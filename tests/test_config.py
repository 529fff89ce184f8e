"""Dataclass configs as CLI defaults, and the fit.py config round trip."""

import argparse
import json

import pytest

from bodymodels.config import add_config_arguments, config_from_args, load_config, save_config
from fitting.config import ClassSettings, FitConfig
from fitting.run import RunConfig


def test_every_field_has_help_and_cli_round_trip(tmp_path):
    import dataclasses

    for cls in (RunConfig, FitConfig, ClassSettings):
        for f in dataclasses.fields(cls):
            if not dataclasses.is_dataclass(f.type) and f.name not in ("fit", "weights"):
                assert f.metadata.get("help"), f"{cls.__name__}.{f.name} has no help text"
    ap = argparse.ArgumentParser()
    add_config_arguments(ap, RunConfig)
    args = ap.parse_args(
        [
            "--holdout",
            "chin,13",
            "--fit-yaw-hypotheses",
            "4",
            "--fit-weights-silhouette",
            "0.5",
            "--no-mimic",
            "--layout",
            "none",
        ]
    )
    cfg = config_from_args(RunConfig, args)
    assert cfg.holdout == ("chin", "13") and cfg.mimic is False and cfg.layout is None
    assert cfg.fit.yaw_hypotheses == 4 and cfg.fit.weights.silhouette == 0.5
    assert config_from_args(RunConfig, ap.parse_args([])) == RunConfig()
    assert "--fit-human-shape-hypothesis-axes" in ap.format_help()  # help texts format (% escaped)
    # per-class settings: one nested type, two defaults, each overridable on its own
    assert args.fit__human__rigid_iterations == 40 and args.fit__quadruped__rigid_iterations == 10
    two = ap.parse_args(["--fit-human-pose-prior", "0.5", "--fit-quadruped-keep-hypotheses", "3"])
    got = config_from_args(RunConfig, two).fit
    assert got.human == dataclasses.replace(FitConfig().human, pose_prior=0.5)
    assert got.quadruped == dataclasses.replace(FitConfig().quadruped, keep_hypotheses=3)
    save_config(tmp_path / "c.json", cfg)
    assert load_config(tmp_path / "c.json", RunConfig) == cfg
    d = json.loads((tmp_path / "c.json").read_text())
    d["fit"]["nonsense"] = 1
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="nonsense"):
        load_config(tmp_path / "bad.json", RunConfig)


def test_fit_script_saves_and_reuses_config(tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "fit_script", Path(__file__).resolve().parents[1] / "scripts" / "fit.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--save-config", str(tmp_path / "run.json"), "--batch-size", "3"]) == 0
    assert load_config(tmp_path / "run.json", RunConfig).batch_size == 3
    assert (
        mod.main(
            ["--config", str(tmp_path / "run.json"), "--save-config", str(tmp_path / "again.json")]
        )
        == 0
    )
    assert load_config(tmp_path / "again.json", RunConfig).batch_size == 3
    assert mod.main(["--list-layouts"]) == 0
    out = capsys.readouterr().out
    assert "stanford_extra24" in out and " 13 tail_end" in out


def test_parse_config_layers_file_then_command_line(tmp_path):
    """--config values become the defaults, options on the command line override them; an
    invalid file is a parser error (exit 2), not a traceback."""
    from bodymodels.config import add_config_file_arguments, parse_config

    ap = argparse.ArgumentParser()
    add_config_file_arguments(ap)
    add_config_arguments(ap, RunConfig)
    _, cfg = parse_config(
        ap, RunConfig, ["--fit-yaw-hypotheses", "6", "--fit-human-pose-prior", "2"]
    )
    save_config(tmp_path / "c.json", cfg)
    args, got = parse_config(ap, RunConfig, ["--config", str(tmp_path / "c.json")])
    assert got == cfg and args.config == str(tmp_path / "c.json")
    ap2 = argparse.ArgumentParser()
    add_config_file_arguments(ap2)
    add_config_arguments(ap2, RunConfig)
    _, over = parse_config(
        ap2, RunConfig, ["--config", str(tmp_path / "c.json"), "--fit-yaw-hypotheses", "2"]
    )
    assert over.fit.yaw_hypotheses == 2 and over.fit.human.pose_prior == 2.0
    (tmp_path / "bad.json").write_text('{"fit": {"human": {"nonsense": 1}}}')
    with pytest.raises(SystemExit) as exc:
        parse_config(ap2, RunConfig, ["--config", str(tmp_path / "bad.json")])
    assert exc.value.code == 2
