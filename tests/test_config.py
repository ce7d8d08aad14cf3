import pytest

from workbench.errors import ConfigError
from workbench.recipe import load_recipe, recipe_from_toml_text, recipe_to_toml


def test_defaults_roundtrip():
    r = load_recipe()
    again = recipe_from_toml_text(recipe_to_toml(r))
    assert again == r
    assert r.sim.num_particles == 50 and r.cameras.num_views == 4 and r.sim.pusher_length == pytest.approx(0.10)


def test_overrides_and_named_updates():
    r = load_recipe(overrides=["task.name=collect", "sim.particle_color=[0.1, 0.2, 0.3]", "cameras.width=64"],
                    updates={"collect": {"episodes": 7, "out": None}})
    assert r.task.name == "collect"
    assert r.sim.particle_color == (0.1, 0.2, 0.3)
    assert r.cameras.width == 64 and r.collect.episodes == 7 and r.collect.out == "data/collect"


@pytest.mark.parametrize(
    "override, needle",
    [
        (["task.name=bogus"], "task.name"),
        (["sim.nope=1"], "unknown recipe field 'sim.nope'"),
        (["sim.num_particles=-3"], ">= 1"),
        (["sim.num_particles=2.5"], "expected an integer"),
        (["cameras.num_views=9"], "<= 8"),
        (["cameras.width=abc"], "expected an integer"),
        (["sim.workspace=[0.5, 0.4, 0, 1]"], "workspace"),
        (["nosection.x=1"], "unknown recipe field 'nosection'"),
        (["justtext"], "section.field=value"),
        (["task.pattern=star"], "pattern"),
    ],
)
def test_validation_errors_are_one_line(override, needle):
    with pytest.raises(ConfigError) as e:
        load_recipe(overrides=override)
    assert needle in str(e.value)
    assert "\n" not in str(e.value)


def test_malformed_and_missing_files(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim\nnum_particles = 3")
    with pytest.raises(ConfigError, match="malformed TOML"):
        load_recipe(bad)
    with pytest.raises(ConfigError, match="recipe not found"):
        load_recipe(tmp_path / "missing.toml")


def test_recipe_files_in_repo_are_valid():
    from workbench.recipe import RECIPES_DIR

    files = sorted(RECIPES_DIR.glob("*.toml"))
    assert files, "recipes/ holds the commands' default recipes"
    for f in files:
        load_recipe(f)
