"""A law of your own in IBVS's slot: the example in docs/examples runs through experiment, baselines and the
Gymnasium environment; a law that does not load is one clear error."""

import json
from pathlib import Path

import numpy as np
import pytest

from sipnav.cli import main
from sipnav.nav.spec import ControlSpec
from sipnav.servo.laws import law_needs_reference, register_law, resolve_law

LAW = str(Path(__file__).resolve().parents[1] / "docs" / "examples" / "centring_law.py") + ":CentringLaw"


def test_a_law_is_named_by_a_built_in_name_a_module_or_a_file(tmp_path):
    assert resolve_law("ibvs") and law_needs_reference("photometric") and not law_needs_reference("ibvs")
    assert resolve_law(LAW).__name__ == "CentringLaw" and ControlSpec(image_law=LAW).image_law == LAW
    assert resolve_law("sipnav.servo.ibvs:IBVS")
    (tmp_path / "broken.py").write_text("raise RuntimeError('nope')\n")
    for spec, words in (("nolaw", "expected a law name"), (str(tmp_path / "none.py") + ":X", "no such file"),
                        (str(tmp_path / "broken.py") + ":X", "does not import"), ("sipnav.servo.ibvs:Nope", "no callable"),
                        ("no_such_module_xyz:X", "does not import")):
        with pytest.raises(ValueError, match=words):
            ControlSpec(image_law=spec)
    register_law("mine", lambda ctx: None)
    assert ControlSpec(image_law="mine").image_law == "mine"
    with pytest.raises(ValueError, match="built-in"):
        register_law("ibvs", lambda ctx: None)


def test_the_example_law_navigates_in_experiment_and_baselines(tmp_path, capsys):
    out = tmp_path / "exp"
    assert main(["experiment", "--subjects", "human1", "--trials", "1", "--duration-s", "2", "--perception", "oracle",
                 "--offset-frac", "0.2", "--workers", "1", "--law", LAW, "--out", str(out)]) == 0
    trials = json.loads((out / "trials.json").read_text())
    t = trials[0] if isinstance(trials, list) else trials["trials"][0]
    assert t["final_trans_mm_breathing"] < 0.5 * 0.2 * 30.0  # it closed more than half the 0.2 d_rib offset
    assert main(["baselines", "--subjects", "human1", "--methods", "oracle", "--x-frac", "0.2", "--duration-s", "0.5",
                 "--workers", "1", "--perception", "oracle", "--law", LAW, "--out", str(tmp_path / "b")]) == 0
    assert LAW in (tmp_path / "b" / "baselines.md").read_text()
    assert main(["experiment", "--law", "nope:Nothing", "--out", str(tmp_path / "x")]) == 2
    assert "does not import" in capsys.readouterr().err


def test_the_example_law_drives_the_gymnasium_policy():
    from sipnav.envs import SipNavEnv, SipNavPolicy

    env = SipNavEnv(subjects=("human1",), offset_frac=0.2, perception="oracle", features=True)
    policy = SipNavPolicy.for_env(env, control=ControlSpec(image_law=LAW))
    obs, info = env.reset(seed=0)
    first = None
    for _ in range(30):
        action = policy(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        first = info["trans_mm"] if first is None else first
        if terminated or truncated:
            break
    assert np.isfinite(action).all() and info["trans_mm"] < first
    with pytest.raises(ValueError, match="reference frame"):
        SipNavPolicy.for_env(env, control=ControlSpec(image_law="photometric"))
    env.close()
