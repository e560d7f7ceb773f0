"""One grammar on the command line: commands grouped by task, one meaning per option name, every option with
help, help defaults that are the code's, --version, and the old spellings still working with a warning."""

import argparse
import re
from dataclasses import fields

import pytest

from sipnav import __version__
from sipnav.cli import COMMAND_GROUPS, LAB_COMMANDS, _modernise, _outcome_line, build_parser, main


def _leaves(parser, words=()):
    """``(command words, parser)`` of every command that takes options (the leaves of the tree)."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield " ".join(words), parser
    for action in subs:
        for name, child in action.choices.items():
            yield from _leaves(child, (*words, name))


def _options(parser):
    return [a for a in parser._actions if a.option_strings and not isinstance(a, (argparse._HelpAction,
                                                                                   argparse._VersionAction))]


PARSER = build_parser()
LEAVES = dict(_leaves(PARSER))


def test_every_command_is_in_one_group_and_the_help_shows_the_groups(capsys):
    top = next(a for a in PARSER._actions if isinstance(a, argparse._SubParsersAction))
    grouped = [c for names in COMMAND_GROUPS.values() for c in names]
    assert sorted(grouped) == sorted(top.choices) and len(grouped) == len(set(grouped))
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    positions = [out.index(f"  {group}:") for group in COMMAND_GROUPS]
    assert positions == sorted(positions)
    for lab_tool in LAB_COMMANDS:  # the research tools live under `lab`, not beside the user's tasks
        assert lab_tool not in top.choices and lab_tool in LEAVES and f"\n    {lab_tool} " not in out or \
            any(k.startswith(f"lab {lab_tool}") for k in LEAVES)


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"sipnav {__version__}"


def _kind(action):
    if action.nargs == 0:
        return "switch"
    return f"value:{getattr(action.type, '__name__', 'str') if action.type else 'str'}:{tuple(action.choices or ())}"


def test_an_option_name_means_one_thing_in_every_command():
    seen: dict[str, dict[str, str]] = {}
    for command, parser in LEAVES.items():
        for action in _options(parser):
            for name in action.option_strings:
                seen.setdefault(name, {})[command] = _kind(action)
    clashes = {name: kinds for name, kinds in seen.items() if len(set(kinds.values())) > 1}
    # --out is a folder or a file by what a command writes; --weights is a str or a Path type: both mean a path
    allowed = {"--out", "--weights", "--init", "--clips", "--data", "--images", "--pl-masks", "--rs-masks", "--record"}
    assert {n: k for n, k in clashes.items() if n not in allowed} == {}
    for command, parser in LEAVES.items():
        for action in _options(parser):
            if "--subjects" in action.option_strings:  # names, never a TOML file (that is --subjects-file)
                assert action.type is None and action.nargs is None, command
            if "--record" in action.option_strings:  # a path wherever a run can be recorded
                assert action.nargs in (None, "?") and action.metavar == "PATH", command
            if "--force" in action.option_strings:
                pytest.fail(f"{command}: --force is ambiguous (newtons or overwrite): --force-n or --overwrite")
            if "--only" in action.option_strings:
                pytest.fail(f"{command}: --only (subjects or jobs?): --subjects or --jobs")


UNITLESS = {"--seed", "--trials", "--workers", "--episodes", "--frames", "--steps", "--threads", "--epochs",
            "--batch-size", "--lr", "--alpha", "--distill", "--mix-repeat", "--pseudo-repeat", "--per-subject", "--every",
            "--seeds", "--offset-frac", "--offset-sign", "--x-frac", "--nominal-x-frac", "--keep-frac", "--max-rotations",
            "--base-epochs", "--adapt-epochs", "--adapt-sim-frames", "--sim-frames", "--mask-threshold", "--fps",
            "--verbose", "--epoch"}


def test_every_option_has_help_and_numbers_carry_their_unit():
    for command, parser in LEAVES.items():
        for action in _options(parser):
            name = action.option_strings[-1]
            assert action.help, f"{command} {name}: no help"
            if action.type is float and name not in UNITLESS:
                assert re.search(r"-(mm|deg|s|n|hz|mhz|db)$", name), f"{command} {name}: a number without its unit"


def test_help_defaults_are_the_code_defaults():
    """A default the help text writes by hand must be the parser's; the parser's must be the library's."""
    for command, parser in LEAVES.items():
        for action in _options(parser):
            m = re.search(r"\(default:? ([^,;)]+)\)", action.help or "")
            claimed = m.group(1).strip() if m else ""
            if re.fullmatch(r"-?[0-9.]+", claimed) or (isinstance(action.default, str) and action.default
                                                        and re.fullmatch(r"[a-z][a-z0-9_]*", claimed)):
                assert claimed == str(action.default), (command, action.option_strings, claimed)
    from sipnav.defaults import DEMO_OFFSET_FRAC, NAVIGATION_S, OFFSET_FRAC, TIE_MM, TRIALS_PER_SUBJECT
    from sipnav.eval.adapt import AdaptConfig
    from sipnav.lusnet.sources import SourceStudyConfig
    from sipnav.lusnet.train import TrainConfig

    def default(command, option):
        return next(a.default for a in _options(LEAVES[command]) if option in a.option_strings)

    assert default("experiment", "--offset-frac") == OFFSET_FRAC
    assert default("demo", "--offset-frac") == DEMO_OFFSET_FRAC
    assert default("experiment", "--trials") == TRIALS_PER_SUBJECT
    for command in ("demo", "experiment", "capture-range", "baselines", "faults", "episode", "bench trial"):
        assert default(command, "--duration-s") == NAVIGATION_S, command
    for command in ("demo", "experiment", "capture-range", "baselines"):
        assert default(command, "--tie-mm") == TIE_MM
    for option, field in (("--epochs", "epochs"), ("--batch-size", "batch_size"), ("--lr", "lr"), ("--seed", "seed"),
                          ("--threads", "threads")):
        assert default("train", option) == getattr(TrainConfig(), field), option
    for f in fields(AdaptConfig):
        option = "--" + f.name.replace("_", "-")
        if any(option in a.option_strings for a in _options(LEAVES["adapt"])):
            assert default("adapt", option) == getattr(AdaptConfig(), f.name), option
    for f in fields(SourceStudyConfig):
        option = "--" + f.name.replace("_", "-")
        if f.name in ("widths", "ks"):
            assert tuple(int(v) for v in default("lab source-study", option).split(",")) == getattr(SourceStudyConfig(), f.name)
        elif any(option in a.option_strings for a in _options(LEAVES["lab source-study"])):
            assert default("lab source-study", option) == getattr(SourceStudyConfig(), f.name), option
    # the demo's subject is the one its help shows
    helptext = LEAVES["demo"].format_help()
    assert f"(default: {default('demo', '--subject')})" in helptext


def test_old_spellings_still_work_and_warn(capsys, tmp_path):
    assert _modernise(["capacity", "--data", "x"]) == ["lab", "capacity", "--data", "x"]
    assert _modernise(["-v", "results", "--only", "a"]) == ["-v", "lab", "results", "--jobs", "a"]
    assert _modernise(["experiment", "--only", "human1", "--duration=2"]) == \
        ["experiment", "--subjects", "human1", "--duration-s=2"]
    assert _modernise(["demo", "--subjects", "my.toml"]) == ["demo", "--subjects-file", "my.toml"]
    assert _modernise(["experiment", "--subjects", "human1"]) == ["experiment", "--subjects", "human1"]  # names stay
    assert _modernise(["segment", "x.png", "--shadow-rule", "off"]) == ["segment", "x.png", "--no-shadow-rule"]
    assert _modernise(["capture-range", "--depth", "", "--inplane=-5"]) == \
        ["capture-range", "--depth-error-mm", "", "--inplane-deg=-5"]
    assert _modernise(["evaluate-real", "--depth-mm", "100"]) == ["evaluate-real", "--depth-mm", "100"]  # current
    err = capsys.readouterr().err
    assert "'sipnav capacity' is now 'sipnav lab capacity'" in err and "--only is now --subjects" in err
    # and through main: a deprecated option reaches the same code
    assert main(["lab", "source-study", "--data", str(tmp_path / "nope")]) == 2
    assert main(["source-study", "--data", str(tmp_path / "nope")]) == 2
    assert "now 'sipnav lab source-study'" in capsys.readouterr().err


def test_the_demo_says_which_sip_it_reached(world):
    subject = world.subject
    m = {"outcome": "neighbouring SIP", "final_trans_mm_neighbour": 0.34, "final_rot_deg_neighbour": 0.2,
         "final_trans_mm_breathing": 34.3, "final_rot_deg_breathing": 7.5}
    line = _outcome_line(m, subject)
    assert "neighbouring SIP" in line and "0.34 mm" in line and str(subject.rib_spacing_mm) in line
    assert "reference SIP, 0.50 mm" in _outcome_line(m | {"outcome": "reference SIP", "final_trans_mm_breathing": 0.5}, subject)
    assert "no SIP" in _outcome_line(m | {"outcome": "not at a SIP"}, subject)
