"""Configuration schema: every bad key, type or value is a ConfigError before anything compiles."""

from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path
from typing import ClassVar

import pytest

from vgbp_jax import agents, config, schema, settings
from vgbp_jax.config import ConfigError
from vgbp_jax.schema import Setting, group, inline, setting, settings_of

NAME = "pendulum-vgbp-lstd"


def load(**overrides):
    return config.load(NAME, overrides)


def test_defaults_are_the_papers_pendulum_settings():
    cfg = config.load(NAME)
    assert cfg["experiment"] == NAME
    assert cfg["algorithm"] == "vgbp-lstd"
    assert cfg["env.name"] == "pendulum"
    assert cfg["gamma"] == 0.97
    assert cfg["critic.lambda"] == 0.3
    assert cfg["critic.a0"] == 0.5
    assert cfg["critic.rbf.counts"] == [20, 20]
    assert cfg["critic.rbf.low"] == pytest.approx([-math.pi, -25.0])
    assert cfg["critic.rbf.high"] == pytest.approx([math.pi, 25.0])
    assert cfg["model.memory"] == 2500
    assert cfg["model.neighbours"] == 30
    assert cfg["model.scaling"] == [1.0, 0.1, 1.0]
    assert cfg["explore.sigma"] == 1.0
    assert cfg["explore.every"] == 3
    assert cfg["env.dt"] == 0.03
    assert cfg["env.steps"] == 100
    assert cfg["env.q"] == [5.0, 0.1]
    assert cfg["env.p"] == [1.0]
    assert cfg["env.a_max"] == 3.0
    assert cfg["seeds"] == 20 and cfg["trials"] == 200
    assert set(cfg) == set(config.schema("pendulum"))


def test_overrides_are_applied_and_normalised():
    cfg = load(gamma=0.9, **{"critic.lambda": 1, "model.scaling": [1, 0.5, 2]})
    assert cfg["gamma"] == 0.9
    assert cfg["critic.lambda"] == 1.0 and isinstance(cfg["critic.lambda"], float)
    assert cfg["model.scaling"] == [1.0, 0.5, 2.0]
    assert all(isinstance(v, float) for v in cfg["model.scaling"])


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"critic.lamda": 0.5}, r"unknown key 'critic.lamda'.*did you mean 'critic.lambda'"),
        ({"gama": 0.9}, r"unknown key 'gama'.*did you mean 'gamma'"),
        ({"model.neighbors": 10}, r"did you mean 'model.neighbours'"),
        ({"totally.unrelated.key": 1}, r"unknown key 'totally.unrelated.key'"),
    ],
)
def test_unknown_key_with_suggestion(overrides, match):
    with pytest.raises(ConfigError, match=match):
        load(**overrides)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("gamma", "fast"),
        ("gamma", True),
        ("gamma", [0.9]),
        ("model.memory", 2500.5),
        ("model.memory", "big"),
        ("model.neighbours", True),
        ("critic.rbf.counts", [20.0, 20]),
        ("critic.rbf.counts", 20),
        ("model.scaling", "1, 0.1, 1"),
        ("critic.solver", 3),
        ("explore.every", 1.5),
    ],
)
def test_ill_typed_value(key, value):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load(**{key: value})


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("gamma", 1.0),
        ("gamma", 1),
        ("gamma", -0.1),
        ("gamma", 2.5),
        ("critic.lambda", -0.01),
        ("critic.lambda", 1.01),
        ("critic.a0", 0.0),
        ("critic.a0", -1.0),
        ("explore.sigma", -1.0),
        ("model.ridge", 0.0),
        ("model.memory", 0),
        ("seeds", 0),
        ("trials", 0),
        ("seed", -1),
        ("explore.every", 0),
        ("env.dt", 0.0),
        ("env.p", [0.0]),
        ("env.q", [-1.0, 0.1]),
        ("gamma", math.nan),
        ("critic.a0", math.inf),
    ],
)
def test_out_of_range_value(key, value):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load(**{key: value})


@pytest.mark.parametrize(
    ("key", "value"), [("gamma", 0.0), ("critic.lambda", 0.0), ("critic.lambda", 1.0)]
)
def test_range_ends_that_are_allowed(key, value):
    assert load(**{key: value})[key] == value


def test_gamma_one_mentions_the_range():
    with pytest.raises(ConfigError, match=r"gamma.*out of range.*\[0, 1\)"):
        load(gamma=1.0)


def test_neighbours_larger_than_memory():
    with pytest.raises(ConfigError, match=r"model\.neighbours.*exceeds"):
        load(**{"model.neighbours": 31, "model.memory": 30})
    with pytest.raises(ConfigError, match=r"model\.neighbours"):
        load(**{"model.neighbours": 3000})
    assert load(**{"model.neighbours": 30, "model.memory": 30})["model.neighbours"] == 30


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("model.scaling", [1.0, 0.1]),
        ("model.scaling", [1.0, 0.1, 1.0, 1.0]),
        ("critic.rbf.counts", [20]),
        ("critic.rbf.counts", [20, 20, 20]),
        ("critic.rbf.low", [-1.0]),
        ("critic.rbf.high", [1.0, 2.0, 3.0]),
        ("env.q", [5.0]),
        ("env.p", [1.0, 1.0]),
        ("env.s0", [3.14]),
    ],
)
def test_wrong_list_length(key, value):
    with pytest.raises(
        ConfigError, match=rf"{key.replace('.', chr(92) + '.')}: expected \d+ values"
    ):
        load(**{key: value})


def test_low_not_below_high():
    with pytest.raises(ConfigError, match=r"critic\.rbf\.low"):
        load(**{"critic.rbf.low": [1.0, -25.0], "critic.rbf.high": [1.0, 25.0]})


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("critic.solver", "cholesky"),
        ("model.replace", "oldest"),
        ("algorithm", "mlac-x"),
        ("env.name", "cartpole"),
    ],
)
def test_unknown_choice(key, value):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load(**{key: value})


def test_unknown_experiment_with_suggestion():
    with pytest.raises(
        ConfigError, match=r"unknown experiment 'pendulum-vgbp-lstdd'.*did you mean"
    ):
        config.load("pendulum-vgbp-lstdd")
    with pytest.raises(ConfigError, match="unknown experiment"):
        config.load("no-such-thing-at-all")
    with pytest.raises(ConfigError, match="does not exist"):
        config.load("/nonexistent/dir/x.toml")


def test_experiment_from_a_toml_path(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text("gamma = 0.9\n[critic]\nlambda = 0.5\n[critic.rbf]\ncounts = [4, 5]\n")
    cfg = config.load(str(path))
    assert cfg["experiment"] == "mine"
    assert cfg["gamma"] == 0.9 and cfg["critic.lambda"] == 0.5
    assert cfg["critic.rbf.counts"] == [4, 5]
    bad = tmp_path / "bad.toml"
    bad.write_text("gamma = = 0.9\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load(str(bad))
    typo = tmp_path / "typo.toml"
    typo.write_text("[critic]\nlamda = 0.5\n")
    with pytest.raises(ConfigError, match=r"did you mean 'critic\.lambda'"):
        config.load(str(typo))


@pytest.mark.parametrize(
    ("text", "key", "value"),
    [
        ("gamma=0.9", "gamma", 0.9),
        ("gamma = 0.9", "gamma", 0.9),
        ("model.memory=200", "model.memory", 200),
        ("model.scaling=[1, 0.1, 1]", "model.scaling", [1, 0.1, 1]),
        ("critic.rbf.counts=[6,6]", "critic.rbf.counts", [6, 6]),
        ("flag=true", "flag", True),
        ("critic.solver=solve", "critic.solver", "solve"),
        ('critic.solver="solve"', "critic.solver", "solve"),
        ("gamma=fast", "gamma", "fast"),
        ("x=1e-6", "x", 1e-6),
        ("x=-3", "x", -3),
        ("name=a=b", "name", "a=b"),
    ],
)
def test_parse_override(text, key, value):
    k, v = config.parse_override(text)
    assert k == key
    assert v == value
    assert type(v) is type(value)


@pytest.mark.parametrize("text", ["gamma", "=0.9", " =1", ""])
def test_parse_override_rejects_malformed(text):
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        config.parse_override(text)


def test_parse_override_then_validate_gamma_fast():
    key, value = config.parse_override("gamma=fast")
    with pytest.raises(ConfigError, match=r"gamma: expected a float, got 'fast'"):
        load(**{key: value})


def test_static_and_traced_parts():
    cfg = load(**{"critic.rbf.counts": [6, 6]})
    static = dict(config.static_part(cfg))
    assert static["critic.rbf.counts"] == (6, 6)
    assert "gamma" not in static and "seeds" not in static and "seed" not in static
    hp = config.traced_part(cfg)
    assert float(hp["gamma"]) == pytest.approx(0.97)
    assert float(hp["critic"]["lambda"]) == pytest.approx(0.3)
    assert "env" not in hp
    # changing a traced value keeps the program, a static one selects another
    assert config.static_part(
        load(gamma=0.5, **{"critic.rbf.counts": [6, 6]})
    ) == config.static_part(cfg)
    assert config.static_part(load(**{"critic.rbf.counts": [6, 7]})) != config.static_part(cfg)
    assert config.static_part(
        load(seeds=3, seed=5, **{"critic.rbf.counts": [6, 6]})
    ) == config.static_part(cfg)


def test_a_periodic_rbf_axis_must_span_the_circle():
    with pytest.raises(config.ConfigError, match="span 2 pi"):
        config.load("pendulum-vgbp-lstd", {"critic.rbf.low": [-3.0, -25.0]})
    cfg = config.load("pendulum-vgbp-lstd", {"critic.rbf.high": [3.141592653589793, 10.0]})
    assert cfg["critic.rbf.high"][1] == 10.0  # the velocity axis is free


# --- the schema is the settings dataclasses ------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Part:
    size: int = setting(3, static=True, lo=1, doc="a size")
    weights: tuple[float, ...] = setting((1.0, 2.0), lo=0.0)


@dataclasses.dataclass(frozen=True)
class _Component:
    prefix: ClassVar[str] = "toy"
    lambda_: float = setting(0.5, hi=1.0, key="lambda")
    shared: _Part = inline(_Part(size=4))
    nested: _Part = group(_Part())


def test_settings_of_derives_dotted_keys_kinds_and_defaults():
    sch = settings_of(_Component)
    assert list(sch) == [
        "toy.lambda",
        "toy.size",
        "toy.weights",
        "toy.nested.size",
        "toy.nested.weights",
    ]
    assert sch["toy.lambda"] == Setting("float", 0.5, hi=1.0)
    assert sch["toy.size"] == Setting("int", 4, static=True, lo=1, doc="a size")  # this use's
    assert sch["toy.nested.size"].default == 3  # the part's own default
    assert sch["toy.weights"] == Setting("float[]", [1.0, 2.0], lo=0.0)  # a list, not a tuple
    assert settings_of(_Component(lambda_=0.25), "other")["other.lambda"].default == 0.25


@pytest.mark.parametrize("algorithm", config.ALGORITHMS)
def test_an_algorithms_schema_is_its_registered_components(algorithm):
    parts = [settings.Experiment, *agents.ALGORITHMS[algorithm].components]
    keys = [k for part in parts for k in settings_of(part)]
    sch = config.schema("manipulator", algorithm)
    assert list(sch) == keys + [k for k in sch if k.startswith("env.") and k != "env.name"]
    for key, s in sch.items():  # every default lies in its own range
        assert s.check(key, s.default) == s.default, key


def test_defaults_come_from_the_dataclasses():
    mlac = config.schema("pendulum", "mlac")
    assert mlac["actor.alpha"].default == settings.MLACActor().rate.alpha == 0.04
    assert mlac["critic.alpha"].default == settings.LLRCritic().rate.alpha
    assert mlac["micro_batch"].default == settings.Experiment().micro_batch == 10
    cfg = config.load("pendulum-mlac")
    assert cfg["actor.neighbours"] == settings.MLACActor().llr.neighbours


def test_a_new_algorithm_is_one_registry_entry(monkeypatch):
    entry = agents.Algorithm(agents.sarsa.make, (settings.SarsaCritic, settings.EpsilonGreedy), "")
    monkeypatch.setitem(agents.ALGORITHMS, "toy", entry)
    cfg = config.validate({"algorithm": "toy", "critic.lambda": 0.5})
    assert cfg["critic.lambda"] == 0.5 and cfg["explore.epsilon_min"] == 0.1
    with pytest.raises(ConfigError, match="actions: not a setting of algorithm toy"):
        config.validate({"algorithm": "toy", "actions": [-1.0, 1.0]})
    with pytest.raises(ConfigError, match=r"is not one of vgbp-lstd, .*toy"):
        config.validate({"algorithm": "tyo"})


def test_the_low_level_schema_imports_nothing_of_the_package():
    source = Path(schema.__file__).read_text()
    modules = {
        node.module if isinstance(node, ast.ImportFrom) else alias.name
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.Import | ast.ImportFrom)
        for alias in node.names
    }
    assert modules and not any(m and m.startswith("vgbp_jax") for m in modules)


DOCS = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"
GENERATED = "<!-- generated by vgbp_jax.config.settings_tables(): do not edit by hand -->\n"
END = "<!-- end of the generated tables -->\n"


def test_the_documented_settings_are_the_dataclasses():
    text = DOCS.read_text()
    documented = text[text.index(GENERATED) + len(GENERATED) : text.index(END)].strip()
    assert documented == config.settings_tables().strip(), (
        "docs/configuration.md: regenerate its tables from config.settings_tables()"
    )
    assert "| `critic.a0` | `0.5` | [0.01, 1e+06] |  | A_0 = a0 I |" in documented
