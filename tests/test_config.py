"""Run configs: YAML, CLI overrides, resolution against the registry, one-line errors."""

import pytest
import yaml

from cogrobot.config import RunConfig, load_config, resolve
from cogrobot.core.errors import ConfigError, PluginError
from cogrobot.registry import get_registry


def write(tmp_path, text):
    p = tmp_path / "run.yaml"
    p.write_text(text)
    return p


def test_flat_component_spec_and_overrides(tmp_path):
    path = write(tmp_path, "name: a\nconditioner: {type: cross-attention, patch_size: 2}\n")
    cfg = load_config(path, sets=["conditioner.patch_size=4", "seed=7"])
    assert cfg.conditioner.type == "cross-attention" and cfg.conditioner.params == {"patch_size": 4}
    assert cfg.seed == 7 and isinstance(cfg.seed, int)
    assert yaml.safe_load(cfg.to_yaml())["conditioner"] == {"type": "cross-attention", "patch_size": 4}


def test_type_flag_replaces_type_and_drops_foreign_params(tmp_path):
    path = write(tmp_path, "conditioner: {type: cross-attention, patch_size: 2}\n")
    assert load_config(path, {"conditioner": "concat"}).conditioner.params == {}
    assert load_config(path, {"conditioner": "cross-attention"}).conditioner.params == {"patch_size": 2}


def test_resolve_fills_plugin_defaults():
    cfg = resolve(load_config(None, {"conditioner": "cross-attention"}), get_registry())
    assert cfg.conditioner.params == {"patch_size": 2}
    assert resolve(cfg, get_registry()) == cfg


def test_digest_changes_with_any_field():
    a = load_config(None)
    b = load_config(None, sets=["seed=1"])
    assert a.digest() != b.digest() and a.digest("name") == b.digest("name")


@pytest.mark.parametrize(
    ("sets", "types", "pattern"),
    [
        (["no_such=1"], None, r"config has no field 'no_such'; valid fields: conditioner, .*seed"),
        (
            ["conditioner.no_such_field=1"],
            {"conditioner": "cross-attention"},
            r"conditioner 'cross-attention' has no field 'no_such_field'; valid fields: patch_size",
        ),
        (
            ["conditioner.patch_size=zero"],
            {"conditioner": "cross-attention"},
            r"conditioner 'cross-attention': field 'patch_size': Input should be a valid integer",
        ),
        (["seed=abc"], None, r"field 'seed'"),
        (["policy.depth=4"], None, r"slot 'policy' is not set; give its type first \(--policy NAME\)"),
        (["novalue"], None, r"expected KEY.PATH=VALUE"),
    ],
)
def test_bad_overrides_are_one_line_errors(sets, types, pattern):
    with pytest.raises(ConfigError, match=pattern) as err:
        resolve(load_config(None, types, sets), get_registry())
    assert "\n" not in str(err.value)


def test_override_errors_name_the_flag_file_errors_the_file(tmp_path):
    for item, what in (("nothing.x=1", "config has no field 'nothing'"), ("train.steps=abc", "field 'train.steps'")):
        with pytest.raises(ConfigError, match=rf"^--set {item}: {what}"):
            load_config(None, None, [item])
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: {bogus: 1}\n")
    with pytest.raises(ConfigError, match=rf"^{bad}: section 'train' has no field 'bogus'"):
        load_config(bad, None, ["train.lr=0.1"])  # a --set elsewhere in the section is not blamed


def test_unknown_plugin_lists_valid_names():
    with pytest.raises(PluginError, match=r"unknown conditioner 'nope'; valid conditioners: concat, cross-attention"):
        resolve(load_config(None, {"conditioner": "nope"}), get_registry())


def test_file_errors_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="config file '.*missing.yaml' not found"):
        load_config(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match=r"run.yaml: invalid YAML at line \d+: expected"):
        load_config(write(tmp_path, "name: a\nseed: [1\n"))
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(write(tmp_path, "- 1\n- 2\n"))
    with pytest.raises(ConfigError, match="run.yaml: config has no field 'genrator'"):
        load_config(write(tmp_path, "genrator: {type: dit-small}\n"))


def test_every_run_config_field_is_described():
    assert all(f.description for f in RunConfig.model_fields.values())


def test_unknown_field_in_a_section_lists_that_sections_fields():
    with pytest.raises(ConfigError, match=r"section 'train' has no field 'bogus'; valid fields: .*batch_size") as err:
        load_config(None, sets=["train.bogus=1"])
    assert "\n" not in str(err.value)
    with pytest.raises(ConfigError, match=r"field 'data.size': Input should be greater than or equal to 8"):
        load_config(None, sets=["data.size=2"])
