"""vfe.config: YAML 1.2 values, overrides against a schema, typed keys, signature checks."""

from __future__ import annotations

import dataclasses
import math

import pytest
import yaml

from vfe.config import (
    ConfigError,
    Key,
    apply_overrides,
    check_kwargs,
    check_values,
    dataclass_keys,
    load_yaml,
    merge,
    parse_value,
    signature_schema,
)


@pytest.mark.parametrize("text, value", [
    ("2e-3", 0.002), ("5e-4", 0.0005), ("1e5", 100000.0), ("1E-3", 0.001), (".5", 0.5), ("-1.5e+2", -150.0),
    ("3", 3), ("010", 10), ("0o17", 15), ("0x1f", 31),
    ("true", True), ("False", False), ("null", None), ("~", None), ("", None),
    ("yes", "yes"), ("off", "off"), ("1:30", "1:30"), ("abc", "abc"), ("'2e-3'", "2e-3"),
    ("[1, 2e-3, x]", [1, 0.002, "x"]), ("{a: 1, b: [true]}", {"a": 1, "b": [True]}),
])
def test_parse_value_yaml_1_2(text, value):
    got = parse_value(text)
    assert got == value and type(got) is type(value)


def test_parse_value_special_floats_and_pyyaml_difference():
    assert parse_value(".inf") == math.inf and parse_value("-.Inf") == -math.inf and math.isnan(parse_value(".nan"))
    assert yaml.safe_load("2e-3") == "2e-3"  # what the YAML 1.1 loader does (why Yaml12Loader exists)
    with pytest.raises(ConfigError, match=r"cannot parse '\[1' as a YAML value"):
        parse_value("[1")


def test_load_yaml(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("train:\n  lr: 2e-3\n  wd: 1e-5\n  on: yes\n")
    assert load_yaml(path) == {"train": {"lr": 0.002, "wd": 1e-5, "on": "yes"}}
    with pytest.raises(FileNotFoundError, match="nope.yaml does not exist"):
        load_yaml(tmp_path / "nope.yaml")
    path.write_text("train: [1\n")
    with pytest.raises(ConfigError, match=f"config file {path} is not valid YAML"):
        load_yaml(path)
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match=f"config file {path} must hold a mapping"):
        load_yaml(path)
    path.write_text("")
    assert load_yaml(path) == {}


SCHEMA = {
    "train": {"lr": Key(1e-3, float, lo=0), "epochs": Key(1, int, lo=1),
              "sched": {"kind": Key("constant", str, choices=("constant", "cosine"))}},
    "extra": None,
}


def test_apply_overrides_with_schema():
    cfg = {"train": {"lr": 1e-3, "epochs": 1, "sched": {"kind": "constant"}}, "extra": {}}
    out = apply_overrides(cfg, ["train.lr=2e-3", "train.epochs=3", "train.sched.kind=cosine", "extra.x.y=[1]"],
                          SCHEMA)
    assert out == {"train": {"lr": 0.002, "epochs": 3, "sched": {"kind": "cosine"}}, "extra": {"x": {"y": [1]}}}
    assert cfg["train"]["lr"] == 1e-3  # the input is not changed
    with pytest.raises(ConfigError, match=r"override 'train\.sched\.knd=x': unknown config key train\.sched\.knd; "
                                          r"valid keys in train\.sched: kind"):
        apply_overrides(cfg, ["train.sched.knd=x"], SCHEMA)
    with pytest.raises(ConfigError, match="unknown config key train.epochz; valid keys in train: epochs, lr, sched"):
        apply_overrides(cfg, ["train.epochz=3"], SCHEMA)
    with pytest.raises(ConfigError, match="unknown config section trian; valid sections: extra, train"):
        apply_overrides(cfg, ["trian.lr=1"], SCHEMA)
    with pytest.raises(ConfigError, match=r"override 'train\.lr' must look like section\.key=value"):
        apply_overrides(cfg, ["train.lr"], SCHEMA)
    with pytest.raises(ConfigError, match=r"train\.lr must be a number >= 0, got 'abc'"):
        apply_overrides(cfg, ["train.lr=abc"], SCHEMA)
    with pytest.raises(ConfigError, match=r"train\.sched\.kind must be 'constant' or 'cosine', got 'step'"):
        apply_overrides(cfg, ["train.sched.kind=step"], SCHEMA)


def test_apply_overrides_without_schema_uses_the_keys_present():
    cfg = {"a": {"b": 1, "c": {"d": 2}}, "open": {}}
    assert apply_overrides(cfg, ["a.c.d=5e-4", "open.k=null"]) == {"a": {"b": 1, "c": {"d": 0.0005}},
                                                                   "open": {"k": None}}
    with pytest.raises(ConfigError, match="unknown config key a.c.e; valid keys in a.c: d"):
        apply_overrides(cfg, ["a.c.e=1"])


def test_merge_a_file_section():
    base = {"train": {"lr": 1e-3, "epochs": 1, "sched": {"kind": "constant"}}, "extra": {}}
    out = merge(base, {"train": {"sched": {"kind": "cosine"}}, "extra": None}, SCHEMA, where="config file f.yaml: ")
    assert out["train"] == {"lr": 1e-3, "epochs": 1, "sched": {"kind": "cosine"}}
    with pytest.raises(ConfigError, match="config file f.yaml: unknown config key train.bogus"):
        merge(base, {"train": {"bogus": 1}}, SCHEMA, where="config file f.yaml: ")
    with pytest.raises(ConfigError, match="train is a section"):
        merge(base, {"train": 3}, SCHEMA)


def test_key_checks_and_normalises():
    assert Key(1, int, lo=0).check("k", 3.0) == 3 and isinstance(Key(1, int).check("k", 3.0), int)
    assert isinstance(Key(1.0, float).check("k", 2), float)
    assert Key("auto", bool, also=("auto",)).check("k", "auto") == "auto"
    with pytest.raises(ConfigError, match="k must be an integer >= 0, got 1.5"):
        Key(1, int, lo=0).check("k", 1.5)
    with pytest.raises(ConfigError, match="k must be an integer, got True"):
        Key(1, int).check("k", True)  # a bool is not a number in a config
    with pytest.raises(ConfigError, match="k must be a boolean"):
        Key(True, bool).check("k", 1)
    with pytest.raises(ConfigError, match=r"k must be a number in \(0, 1\), got 0"):
        Key(0.5, float, lo=0, hi=1, lo_open=True, hi_open=True).check("k", 0)
    assert Key(None, int, lo=1).check("k", None) is None  # default None: optional
    with pytest.raises(ConfigError, match="k must be an integer >= 1, got None"):
        Key(3, int, lo=1).check("k", None)
    assert check_values({"s": {"a": 2}}, {"s": {"a": Key(1.0, float), "b": Key("x", str)}}) == \
        {"s": {"a": 2.0, "b": "x"}}


def test_dataclass_sections():
    @dataclasses.dataclass
    class Cfg:
        rate: float = 1.0
        clip: float | None = None
        n: int = 1
        sizes: tuple[int, ...] = (1,)
        other: object = None

    keys = dataclass_keys(Cfg)
    assert set(keys) == {"rate", "clip", "n", "sizes"} and keys["clip"].nullable
    out = check_values({"c": {"rate": 2, "clip": None, "sizes": [1.0, 2]}}, {"c": Cfg})
    assert out == {"c": {"rate": 2.0, "clip": None, "sizes": [1, 2]}}
    with pytest.raises(ConfigError, match="c.rate must be a number, got '2e-3x'"):
        check_values({"c": {"rate": "2e-3x"}}, {"c": Cfg})
    with pytest.raises(ConfigError, match="unknown config key c.rat; valid keys in c: clip, n, other, rate, sizes"):
        apply_overrides({"c": {}}, ["c.rat=1"], {"c": Cfg})


def _policy_factory(policy, env, learning_rate=3e-4, target_kl=None, *, seed=None):
    """A stand-in with the shape of an SB3 algorithm's constructor."""


def test_check_kwargs_against_a_signature():
    check_kwargs("ppo", {"learning_rate": 1e-3, "target_kl": 0.02, "seed": 1}, _policy_factory,
                 exclude=("policy", "env"))
    with pytest.raises(ConfigError, match=r"unknown config key ppo\.not_an_arg \(not an argument of .*_policy_factory"
                                          r"\); valid keys: learning_rate, seed, target_kl"):
        check_kwargs("ppo", {"not_an_arg": 1}, _policy_factory, exclude=("policy", "env"))
    with pytest.raises(ConfigError, match="ppo.env"):
        check_kwargs("ppo", {"env": 1}, _policy_factory, exclude=("policy", "env"))
    check_kwargs("any", {"whatever": 1}, lambda **kw: None)  # **kwargs: every key accepted
    schema = {"ppo": signature_schema(_policy_factory, exclude=("policy", "env"))}
    assert apply_overrides({"ppo": {}}, ["ppo.target_kl=2e-2"], schema) == {"ppo": {"target_kl": 0.02}}
    with pytest.raises(ConfigError, match="unknown config key ppo.env; valid keys in ppo: learning_rate, seed, "
                                          "target_kl"):
        apply_overrides({"ppo": {}}, ["ppo.env=x"], schema)


def test_check_kwargs_against_stable_baselines3_ppo():
    sb3 = pytest.importorskip("stable_baselines3")
    check_kwargs("ppo", {"target_kl": 0.02, "n_steps": 64}, sb3.PPO, exclude=("policy", "env"))
    with pytest.raises(ConfigError, match=r"ppo\.not_an_arg .*valid keys: .*learning_rate.*target_kl"):
        check_kwargs("ppo", {"not_an_arg": 1}, sb3.PPO, exclude=("policy", "env"))
    cfg = apply_overrides({"ppo": {"learning_rate": 5e-4}}, ["ppo.target_kl=0.02"], {"ppo": sb3.PPO})
    assert cfg["ppo"] == {"learning_rate": 5e-4, "target_kl": 0.02}
    with pytest.raises(ConfigError, match="unknown config key ppo.not_an_arg; valid keys in ppo: .*target_kl"):
        apply_overrides({"ppo": {}}, ["ppo.not_an_arg=1"], {"ppo": sb3.PPO})
