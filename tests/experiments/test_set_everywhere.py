"""``--set FIELD=VALUE`` on every command that trains GHMs: ``gpi-study`` and ``bench ogbench`` check it as ``tdflow
run`` does (one line, before any work), the value reaches the preset the command runs, and no such command lacks
the flag."""

from __future__ import annotations

import argparse
import importlib
import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from tdflow.bench import ogbench
from tdflow.cli import COMMANDS, main
from tdflow.errors import TdflowError
from tdflow.experiments import planning_study as study
from tdflow.experiments.presets import Variant

# command -> its arguments at the tiny preset
TINY = {"gpi-study": ["maze", "--preset", "tiny"], "bench ogbench": ["--preset", "tiny"]}
# the commands that train GHMs; a command with --seeds or a GHM method flag is found without being listed here
GHM_TRAINERS = {"run", "bench quality", "bench ogbench", "gpi-study", "train", "train-ghm"}
# the commands that train the other models: TD3 policies, FB, the RND explorer
OTHER_TRAINERS = {"train-policy", "train-fb", "collect"}


def _no_work(*args: object, **kwargs: object) -> None:
    raise AssertionError("work started before --set was checked")


@pytest.mark.parametrize("command", sorted(TINY))
@pytest.mark.parametrize(("setting", "field"), [("nosuchfield=1", "nosuchfield"), ("lr=-1", "lr"),
                                                ("steps=0", "steps")])
def test_a_bad_setting_is_one_line_before_any_work(command: str, setting: str, field: str, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    for module in (study, ogbench):
        monkeypatch.setattr(module, "ensure_data", _no_work)
    out, cache = tmp_path / "out", tmp_path / "cache"
    argv = [*command.split(), *TINY[command], "--set", setting, "--out", str(out), "--cache", str(cache)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tdflow: error: ") and "\n" not in err and field in err, err
    assert not out.exists() and not cache.exists()


def _args(command: str, *extra: str) -> argparse.Namespace:
    """The parsed flags of ``command`` at the tiny preset, as its parser reads them."""
    parser = argparse.ArgumentParser()
    (study if command == "gpi-study" else ogbench).add_arguments(parser)
    return parser.parse_args([*TINY[command], *extra])


def test_gpi_study_settings_reach_its_ghms() -> None:
    base = study.get_study_preset("maze", "tiny")
    p = study.preset_from(_args("gpi-study", "--set", "steps=21", "--set", "widths=[8,8]"))
    assert dict(p.ghm_overrides) == {**dict(base.ghm_overrides), "steps": 21, "widths": (8, 8)}
    assert dict(p.settings) == {"steps": 21, "widths": (8, 8)} and "--set steps=21" in p.note
    # the switching GHM inherits them, but its own preset settings (its steps) keep their values
    assert p.switch_overrides == base.switch_overrides == (("steps", 20),)
    fps = {study.ghm_fingerprint(q, "td2-cfm", 0.99, (), 0, Path("d"), "fb") for q in (base, p)}
    assert len(fps) == 2  # a GHM of other settings is never reused
    assert study.preset_from(_args("gpi-study")) == base
    with pytest.raises(TdflowError, match="use --seeds"):
        study.preset_from(_args("gpi-study", "--set", "seed=1"))


def test_gpi_study_paper_preset_samples_diffusion_ghms_in_40_steps() -> None:
    """The paper study's TD-DD and TD²-DD GHMs take the experiment presets' 40 DDIM steps, in their fingerprints
    too; the flow GHMs do not; a --set of the same field wins over the method's override."""
    p = study.get_study_preset("maze", "paper")
    assert p.overrides_for("td-dd")["ddim_steps"] == p.overrides_for("td2-dd")["ddim_steps"] == 40
    assert "ddim_steps" not in p.overrides_for("td2-cfm")
    plain = study.dataclasses.replace(p, method_overrides=())
    fp = {q: study.ghm_fingerprint(q, "td2-dd", 0.99, (), 0, Path("d"), "fb") for q in (p, plain)}
    assert fp[p] != fp[plain]
    assert study.ghm_fingerprint(p, "td2-cfm", 0.99, (), 0, Path("d"), "fb") == \
        study.ghm_fingerprint(plain, "td2-cfm", 0.99, (), 0, Path("d"), "fb")
    # (a study of flow GHMs refuses the diffusion field in --set; one of diffusion GHMs alone takes it)
    q = study.with_study_settings(study.dataclasses.replace(p, ghm_methods=("td-dd", "td2-dd"), switch_gamma=None),
                                  {"ddim_steps": 30})
    assert q.overrides_for("td-dd")["ddim_steps"] == q.overrides_for("td2-dd")["ddim_steps"] == 30


def test_bench_ogbench_settings_reach_its_rows_and_its_record(tmp_path: Path) -> None:
    p = ogbench.preset_from(_args("bench ogbench", "--set", "steps=21"))
    assert all(p.row_overrides(m, Variant(""))["steps"] == 21 for m in p.methods)
    ogbench.record_preset(tmp_path, p)
    assert json.loads((tmp_path / "preset-medium.json").read_text())["settings"] == {"steps": 21}
    with pytest.raises(TdflowError, match="with --set steps=21, not \\(none\\)"):  # rows of two settings never mix
        ogbench.record_preset(tmp_path, ogbench.preset_from(_args("bench ogbench")))


def _parsers() -> Iterator[tuple[str, argparse.ArgumentParser]]:
    """Every command's parser as ``tdflow.cli.main`` builds it, and each subcommand's (``bench quality``)."""
    def walk(name: str, parser: argparse.ArgumentParser) -> Iterator[tuple[str, argparse.ArgumentParser]]:
        yield name, parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub, p in action.choices.items():
                    yield from walk(f"{name} {sub}", p)

    for name, (module, _) in COMMANDS.items():
        parser = argparse.ArgumentParser(prog=f"tdflow {name}")
        importlib.import_module(module).add_arguments(parser)
        yield from walk(name, parser)


def test_every_training_command_takes_set() -> None:
    flags = {name: {o for a in p._actions for o in a.option_strings} for name, p in _parsers()}
    assert set(flags) >= GHM_TRAINERS
    found = {n for n, f in flags.items() if f & {"--seeds", "--method", "--methods"}}
    assert found >= GHM_TRAINERS - {"gpi-study"}  # the flags find them (the study's methods are its preset's)
    assert set(flags) >= OTHER_TRAINERS
    missing = sorted(n for n in found | GHM_TRAINERS | OTHER_TRAINERS if "--set" not in flags[n])
    assert not missing, f"commands that train GHMs without --set: {missing}"
