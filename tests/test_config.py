"""The fleet file: presets, class resolution by pattern, and errors that name the full key path."""
from __future__ import annotations

import pytest

from ffcomp.service.config import PRESETS, load_fleet, parse_fleet, preset
from ffcomp.service.errors import ConfigError


def test_default_fleet_has_the_papers_two_robots() -> None:
    fleet = load_fleet()
    ssl, trk = fleet.class_for("bot-7"), fleet.class_for("tracked-1")
    assert (ssl.name, trk.name, fleet.class_for("hector").name) == ("ssl", "tracked", "tracked")
    assert ssl.settings.n_axes == 3 and ssl.settings.n_in == 6 and ssl.settings.n_extra == 0
    assert list(ssl.settings.input_bounds) == [2.0, 2.0, 10.0, 3.0, 3.0, 50.0]
    assert list(ssl.settings.output_bounds) == [1.0, 1.0, 5.0] and ssl.settings.min_samples == 800
    assert trk.settings.n_axes == 2 and trk.settings.n_extra == 2 and trk.settings.n_in == 6
    assert list(trk.settings.output_bounds) == [0.3, 0.5] and trk.settings.min_samples == 500
    assert ssl.learner == trk.learner == "lwpr" and ssl.tau == trk.tau == 0.1
    assert ssl.params["init_D"] == 50.0 and trk.params["init_D"] == 100.0
    for cls in (ssl, trk):
        comp = cls.make_compensator()
        assert comp.learner.n_in == cls.settings.n_in and comp.learner.n_out == cls.settings.n_axes


def test_presets_are_complete_classes() -> None:
    for name in PRESETS:
        t = preset(name)
        assert {"learner", "tau", "tolerance", "history", "params", "settings"} <= set(t)


def test_patterns_first_match_wins_and_overrides_merge_over_the_preset() -> None:
    fleet = parse_fleet('''
[classes.ssl]
preset = "ssl_omni"
tau = 0.08
[classes.ssl.settings]
min_samples = 5
[classes.lin]
preset = "ssl_omni"
learner = "rls"
[classes.lin.params]
lam = 0.995
[robots]
default = "ssl"
[robots.patterns]
"lin-*" = "lin"
"l*" = "ssl"
''')
    assert fleet.class_for("lin-1").name == "lin" and fleet.class_for("lx").name == "ssl"
    ssl = fleet.classes["ssl"]
    assert ssl.tau == 0.08 and ssl.settings.min_samples == 5 and ssl.settings.n_axes == 3
    assert ssl.params["init_D"] == 50.0  # the preset's params stay
    lin = fleet.classes["lin"]
    # LWPR params do not leak into RLS: the preset's RLS parameters, with the class's over them
    assert lin.learner == "rls" and lin.params == {"lam": 0.995, "delta": 1.0}
    assert lin.config_dict()["settings"]["input_bounds"] == [2.0, 2.0, 10.0, 3.0, 3.0, 50.0]


@pytest.mark.parametrize("text, names", [
    ('[classes.a]\npreset = "ssl_omni"\n[classes.a.settings]\nn_axis = 3', "classes.a.settings.n_axis"),
    ('[classes.a]\npreset = "ssl_omni"\n[classes.a.params]\ninitD = 3.0', "classes.a.params.initD"),
    ('[classes.a]\nlearner = "rls"\ndelay = 0.1', "classes.a.delay"),
    ('[classes.a]\nlearner = "rls"\n[server]\nqueue = 5', "server.queue"),
    ('[classes.a]\nlearner = "rls"\n[server]\nlearning = "fork"', "server.learning"),
    ('[classes.a]\nlearner = "rls"\n[robots]\ndefault = "a"\nfallback = "a"', "robots.fallback"),
    ('[classes.a]\nlearner = "rls"\n[robots]\ndefault = "b"', "robots.default"),
    ('[classes.a]\nlearner = "rls"\n[robots.patterns]\n"x*" = "nope"', 'robots.patterns."x*"'),
    ('[classes.a]\nlearner = "mlp"', "classes.a.learner"),
    ('[classes.a]\npreset = "boat"', "classes.a.preset"),
    ('[classes.a]\nlearner = "rls"\ntau = -0.1', "classes.a.tau"),
    ('[classes.a]\nlearner = "rls"\nhistory = 0', "classes.a.history"),
    ('[classes.a]\nlearner = "rls"\n[classes.a.params]\nlam = 7.0', "classes.a.params"),
    ('[classes.a]\npreset = "ssl_omni"\n[classes.a.settings]\noutput_bounds = [1.0, 1.0]', "classes.a.settings"),
    ('[classes.a]\nlearner = "rls"\nparams = 3', "classes.a.params"),
    ('[robots]\ndefault = "a"', "classes"),
    ("colour = 'red'", "colour"),
    ("[classes.a\n", "not valid TOML"),
])
def test_errors_name_the_key(text: str, names: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_fleet(text, source="fleet.toml")
    assert names in str(exc.value) and str(exc.value).startswith("fleet.toml:")


def test_learning_runs_in_a_thread_unless_the_fleet_or_the_command_line_says_process(tmp_path) -> None:
    import json
    import subprocess
    import sys

    assert parse_fleet('[classes.a]\nlearner = "rls"').server.learning == "thread"
    fleet = tmp_path / "fleet.toml"
    fleet.write_text('[server]\nlearning = "process"\n[classes.a]\nlearner = "rls"')
    assert load_fleet(fleet).server.learning == "process"

    def resolved(*args: str) -> str:
        out = subprocess.run([sys.executable, "-m", "ffcomp", "serve", "--check-config", *args], capture_output=True,
                             text=True, timeout=60, check=True).stdout
        return json.loads(out)["server"]["learning"]

    assert resolved("--fleet", str(fleet)) == "process"
    assert resolved("--fleet", str(fleet), "--learning", "thread") == "thread"
    assert resolved("--learning", "process") == "process"


def test_missing_file_is_a_config_error(tmp_path) -> None:
    with pytest.raises(ConfigError, match="cannot read fleet file"):
        load_fleet(tmp_path / "nope.toml")


# ----------------------------------------------------------------------------- Zenoh flags
def _zargs(*argv: str):
    import argparse

    from ffcomp.schemas.zconf import add_zenoh_args

    return add_zenoh_args(argparse.ArgumentParser()).parse_args(list(argv))


def test_zenoh_defaults_are_hermetic_peer_mode() -> None:
    from ffcomp.schemas.zconf import zenoh_config

    conf = zenoh_config(_zargs(), default_listen=["tcp/127.0.0.1:7447"])
    assert conf.get_json("mode") == '"peer"'
    assert conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:7447"]'
    assert conf.get_json("connect/endpoints") == "[]"
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("scouting/gossip/enabled") == "false"


def test_zenoh_flags_pass_through(tmp_path) -> None:
    from ffcomp.schemas.zconf import zenoh_config

    conf = zenoh_config(_zargs("--mode", "client", "--connect", "tcp/10.0.0.1:7447", "--connect", "tcp/10.0.0.2:7447",
                               "--cfg", "transport/link/tx/lease:3000", "--cfg", 'listen/endpoints:["tcp/127.0.0.1:0"]',
                               "--multicast-scouting"), default_listen=["tcp/127.0.0.1:7447"])
    assert conf.get_json("mode") == '"client"'
    assert conf.get_json("connect/endpoints") == '["tcp/10.0.0.1:7447","tcp/10.0.0.2:7447"]'
    assert conf.get_json("transport/link/tx/lease") == "3000"
    assert conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:0"]'  # --cfg is applied last
    assert conf.get_json("scouting/multicast/enabled") == "true"
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] }, /* a comment */ }')
    conf = zenoh_config(_zargs("--config", str(f)), default_listen=["tcp/127.0.0.1:7447"])
    assert conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:0"]'  # the file replaces our defaults
    for bad in (["--cfg", "no_colon"], ["--cfg", "not/a/key:1"], ["--config", str(tmp_path / "missing.json5")]):
        with pytest.raises(ValueError):
            zenoh_config(_zargs(*bad))


# ----------------------------------------------------------------------------- fleet limits
def test_robot_limit_and_restored_model_must_fit_its_class() -> None:
    from ffcomp.schemas.errors import MessageError
    from ffcomp.service.robot import Fleet

    fleet = Fleet(parse_fleet('[server]\nmax_robots = 2\n[classes.a]\nlearner = "rls"\n'
                              '[classes.a.settings]\nn_axes = 2\nuse_acc = false\n'))
    fleet.get_or_create("r1")
    fleet.get_or_create("r2")
    assert fleet.get_or_create("r1")[1] is False  # known robots are still served
    with pytest.raises(MessageError) as exc:
        fleet.get_or_create("r3")
    assert exc.value.code == "overloaded" and "max_robots" in str(exc.value)
    other = load_fleet().class_for("bot").make_compensator()  # 3 axes
    with pytest.raises(ConfigError, match="n_axes=3"):
        fleet.install("r1", other, n=5)
