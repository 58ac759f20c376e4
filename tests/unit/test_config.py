"""Service configuration: TOML parameters, zenoh configs from deploy/, the CLI's exit code 2."""

import subprocess
import sys

import pytest

from services.controller.core import ControllerParams
from services.runtime.bus import build_config
from services.runtime.config import DEPLOY_DIR, ConfigError, load_params
from twin.plant import TwinParams


def test_shipped_parameter_files_load_and_match_defaults():
    assert load_params(TwinParams, DEPLOY_DIR / "params" / "twin.toml") == TwinParams()
    ctl = load_params(ControllerParams, DEPLOY_DIR / "params" / "controller.toml")
    default = ControllerParams()
    assert (ctl.gains.kp, ctl.gains.kd) == (default.gains.kp, default.gains.kd)
    assert (ctl.m_nom, ctl.stop, ctl.ref_timeout_s) == (default.m_nom, default.stop, default.ref_timeout_s)


def test_nested_tables_and_overrides(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('m_nom = 50.0\n[gains]\nkp = [-1.0, -2.0, -3.0]\nkd = [-1.0, -1.0, -1.0]\nsource = "t"\n')
    p = load_params(ControllerParams, f, {"m_nom": 55.0})
    assert p.m_nom == 55.0 and p.gains.kp == (-1.0, -2.0, -3.0)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("m_nom = -3.0\n", "load"),
        ("[gains]\nkp = [-1.0, -2.0]\nkd = [-1.0, -1.0, -1.0]\nsource = 't'\n", "3 elements"),
        ("[gains]\nkp = [1.0, -2.0, -3.0]\nkd = [-1.0, -1.0, -1.0]\nsource = 't'\n", "negative"),
        ("bogus = 1\n", "unknown parameter bogus"),
        ("m_nom = = 3\n", "invalid TOML"),
    ],
)
def test_bad_controller_params(tmp_path, text, needle):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=needle):
        load_params(ControllerParams, f)


def test_zenoh_configs_from_deploy_parse_and_bad_keys_are_config_errors(tmp_path):
    for name in ("router.json5", "client.json5"):
        conf = build_config(DEPLOY_DIR / "zenoh" / name)
        assert conf.get_json("scouting/multicast/enabled") == "false"
    assert "127.0.0.1" in build_config(connect=["tcp/127.0.0.1:1"]).get_json("connect/endpoints")
    with pytest.raises(ConfigError, match="not found"):
        build_config(tmp_path / "missing.json5")
    with pytest.raises(ConfigError, match="bad zenoh config"):
        build_config(overrides=["mode:\"rooter\""])
    with pytest.raises(ConfigError, match="KEY:VALUE"):
        build_config(overrides=["novalue"])


@pytest.mark.parametrize(
    "argv",
    [
        ["twin", "--load-kg", "-1"],
        ["twin", "--params", "/nonexistent.toml"],
        ["controller", "--gains", "nope"],
        ["router", "--cfg", "mode:\"rooter\""],
        ["reference", "--scenario", "nowhere"],
        ["nosuchverb"],
    ],
)
def test_services_exit_2_with_one_line_on_bad_config(argv):
    proc = subprocess.run([sys.executable, "-m", "services.cli", *argv], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
