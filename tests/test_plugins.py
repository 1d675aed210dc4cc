"""The plugin registry: built-ins, entry points, broken and disabled plugins, name collisions."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from cogrobot.core.errors import PluginError
from cogrobot.registry import BUILTIN_MODULES, DISABLE_ENV, Registry

COGROBOT = str(Path(sys.executable).with_name("cogrobot"))


def make_dist(root: Path, dist: str, entry: str, module: str, source: str) -> Path:
    """Write an installed-looking distribution (dist-info + module) into ``root``."""
    root.mkdir(parents=True, exist_ok=True)
    (root / f"{module}.py").write_text(textwrap.dedent(source))
    info = root / f"{dist.replace('-', '_')}-0.3.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.3\n")
    (info / "entry_points.txt").write_text(f"[cogrobot]\n{entry} = {module}\n")
    return root


GOOD = """
    from cogrobot.core import ComponentConfig, FlowConditioner
    from cogrobot.hookspecs import hookimpl
    from cogrobot.plugins.conditioners import NoConditioner

    class Twin(NoConditioner):
        name = "{name}"

    @hookimpl
    def register_flow_conditioners(register):
        register(Twin)
"""


def test_builtins_all_ok():
    reg = Registry(entry_points=False, disabled=frozenset())
    assert [p.name for p in reg.plugins] == list(BUILTIN_MODULES)
    assert all(p.status == "ok" for p in reg.plugins), [(p.name, p.error) for p in reg.plugins if p.status != "ok"]
    assert {"none", "concat", "cross-attention"} <= set(reg.names("conditioner"))


def test_plugin_that_raises_on_import_is_broken_and_the_rest_works(tmp_path, monkeypatch):
    site = make_dist(tmp_path, "cogrobot-boom", "boom", "boom_plugin", "raise RuntimeError('kaboom at import')\n")
    monkeypatch.syspath_prepend(str(site))
    reg = Registry(disabled=frozenset())
    boom = next(p for p in reg.plugins if p.name == "boom")
    assert boom.status == "broken" and "RuntimeError: kaboom at import" in boom.error
    assert boom.distribution == "cogrobot-boom" and boom.version == "0.3"
    assert reg.build("conditioner", "concat").added_channels == 4
    # and through the CLI: listed as broken, exit 0
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run([COGROBOT, "plugins", "list", "--json"], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    row = next(r for r in json.loads(out.stdout) if r["name"] == "boom")
    assert row["status"] == "broken" and "kaboom" in row["error"]


def test_misspelt_hook_is_broken(tmp_path, monkeypatch):
    src = "from cogrobot.hookspecs import hookimpl\n@hookimpl\ndef register_flow_conditioner(register):\n    pass\n"
    monkeypatch.syspath_prepend(str(make_dist(tmp_path, "cogrobot-typo", "typo", "typo_plugin", src)))
    reg = Registry(disabled=frozenset())
    typo = next(p for p in reg.plugins if p.name == "typo")
    assert typo.status == "broken" and "register_flow_conditioner" in typo.error
    assert "concat" in reg.names("conditioner")


def test_plugin_that_raises_while_registering_is_broken(tmp_path, monkeypatch):
    src = "from cogrobot.hookspecs import hookimpl\n@hookimpl\ndef register_simulators(register):\n    register(42)\n"
    monkeypatch.syspath_prepend(str(make_dist(tmp_path, "cogrobot-bad", "bad", "bad_plugin", src)))
    reg = Registry(disabled=frozenset())
    bad = next(p for p in reg.plugins if p.name == "bad")
    assert bad.status == "broken" and "does not subclass Simulator" in bad.error


def test_third_party_name_taken_is_conflicting_and_the_builtin_wins(tmp_path, monkeypatch):
    site = make_dist(tmp_path, "cogrobot-twin", "twin", "twin_plugin", GOOD.format(name="concat"))
    monkeypatch.syspath_prepend(str(site))
    reg = Registry(disabled=frozenset())
    assert reg.build("conditioner", "concat").added_channels == 4  # the built-in, not the intruder's 0
    assert reg.entries["conditioner"]["concat"].module == "cogrobot.plugins.conditioners"
    (twin,) = reg.conflicts
    assert (twin.status, twin.module, twin.plugin.distribution) == ("conflicting", "twin_plugin", "cogrobot-twin")
    assert "cogrobot.plugins.conditioners" in twin.error and f"{DISABLE_ENV}=twin" in twin.error
    # every command keeps working; the listing shows the intruder with its distribution and the way out
    env = {k: v for k, v in os.environ.items() if k != DISABLE_ENV}
    env["PYTHONPATH"] = str(site)
    out = subprocess.run([COGROBOT, "plugins", "list", "--json"], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    rows = [r for r in json.loads(out.stdout) if r["kind"] == "conditioner" and r["name"] == "concat"]
    assert [(r["status"], r["distribution"]) for r in rows] == [("ok", "cogrobot"), ("conflicting", "cogrobot-twin")]
    assert f"{DISABLE_ENV}=twin" in rows[1]["error"]
    out = subprocess.run(
        [COGROBOT, "config", "show", "--conditioner", "concat"], env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    # the way out: disabling the intruder leaves no conflict
    assert not Registry(disabled=frozenset({"twin"})).conflicts


def test_builtin_wins_whatever_the_hook_order(tmp_path, monkeypatch):
    src = GOOD.format(name="concat").replace("@hookimpl\n", "@hookimpl(trylast=True)\n")  # called before built-ins
    monkeypatch.syspath_prepend(str(make_dist(tmp_path, "cogrobot-twin", "twin", "twin3_plugin", src)))
    reg = Registry(disabled=frozenset())
    assert reg.entries["conditioner"]["concat"].module == "cogrobot.plugins.conditioners"
    assert [(c.module, c.status) for c in reg.conflicts] == [("twin3_plugin", "conflicting")]


def test_two_builtins_with_one_name_name_both_modules(tmp_path, monkeypatch):
    (tmp_path / "twin_builtin.py").write_text(textwrap.dedent(GOOD.format(name="concat")))
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(PluginError) as err:
        Registry(builtins=("cogrobot.plugins.conditioners", "twin_builtin"), entry_points=False, disabled=frozenset())
    msg = str(err.value)
    assert "'concat' is registered twice" in msg
    assert "cogrobot.plugins.conditioners" in msg and "twin_builtin" in msg


def test_third_party_plugin_listed_with_distribution(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(
        str(make_dist(tmp_path, "cogrobot-twin", "twin", "twin2_plugin", GOOD.format(name="twin")))
    )
    reg = Registry(disabled=frozenset())
    entry = reg.entries["conditioner"]["twin"]
    assert (entry.status, entry.plugin.distribution, entry.plugin.version) == ("ok", "cogrobot-twin", "0.3")


def test_disable_by_component_or_plugin_name(monkeypatch):
    monkeypatch.setenv(DISABLE_ENV, "concat, film")
    reg = Registry()
    assert "concat" not in reg.names("conditioner") and "film" not in reg.names("conditioner")
    assert reg.entries["conditioner"]["concat"].status == "disabled"
    with pytest.raises(PluginError, match="conditioner 'concat' is disabled"):
        reg.get("conditioner", "concat")
    film = next(p for p in reg.plugins if p.name == "film")
    assert film.status == "disabled"


def test_contrib_film_installed_and_hidden_by_env_var():
    env = {k: v for k, v in os.environ.items() if k != DISABLE_ENV}
    rows = json.loads(
        subprocess.run(
            [COGROBOT, "plugins", "list", "--json"], env=env, capture_output=True, text=True, check=True
        ).stdout
    )
    film = next(r for r in rows if r["name"] == "film")
    assert (film["kind"], film["distribution"], film["version"], film["status"]) == (
        "conditioner",
        "cogrobot-film",
        "0.1.0",
        "ok",
    )
    env[DISABLE_ENV] = "film"
    rows = json.loads(
        subprocess.run(
            [COGROBOT, "plugins", "list", "--json", "--kind", "conditioner"],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    assert "film" not in [r["name"] for r in rows]


def test_unknown_name_lists_valid_ones():
    reg = Registry(entry_points=False)
    with pytest.raises(PluginError, match=r"unknown conditioner 'nope'; valid conditioners: concat, cross-attention"):
        reg.get("conditioner", "nope")


def test_component_without_name_or_description_is_refused():
    from pydantic import Field

    from cogrobot.core import ComponentConfig
    from cogrobot.plugins.conditioners import NoConditioner

    with pytest.raises(TypeError, match="kebab-case"):
        type("Bad", (NoConditioner,), {"name": "Not_Kebab"})

    class Cfg(ComponentConfig):
        x: int = Field(1)

    with pytest.raises(TypeError, match="needs a description"):
        type("Bad2", (NoConditioner,), {"name": "bad-two", "Config": Cfg})
