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
        (["plan.lr=nan"], "plan.lr: expected a finite number"),
        (["sim.max_push_length=inf"], "expected a finite number"),
        (["sim.workspace=[0.3, 0.7, -inf, 0.2]"], "sim.workspace[2]: expected a finite number"),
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
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage\x00")
    with pytest.raises(ConfigError, match="not a text"):
        load_recipe(binary)
    with pytest.raises(ConfigError, match="is a directory"):
        load_recipe(tmp_path)


def test_seeds_are_bounded_to_64_bit_generators():
    """Seeds up to 2^63 - 1 (torch's generators take no more); beyond that a one-line ConfigError,
    also for an evaluation whose last trial's seed (seed_offset + trials - 1) would pass it."""
    from workbench.config import SEED_MAX

    assert load_recipe(overrides=[f"task.seed={SEED_MAX}"]).task.seed == SEED_MAX
    for o in (f"task.seed={SEED_MAX + 1}", f"episode.policy_seed={2**64}", f"collect.seed={2**70}",
              f"eval.seeds=[1, {2**64}]", f"eval.seed_offset={SEED_MAX}"):
        with pytest.raises(ConfigError) as e:
            load_recipe(overrides=[o, "eval.trials=2"])
        assert "\n" not in str(e.value), o


def test_recipe_files_in_repo_are_valid():
    from workbench.recipe import RECIPES_DIR

    files = sorted(RECIPES_DIR.glob("*.toml"))
    assert files, "recipes/ holds the commands' default recipes"
    for f in files:
        load_recipe(f)


def test_resolved_configs_carry_a_schema_and_old_ones_are_migrated(tmp_path):
    """A resolved config of an older schema reads as the run it records, not with today's defaults."""
    import tomllib

    from workbench.recipe import SCHEMA_VERSION, save_resolved

    r = load_recipe()
    assert r.plan.leak_weight > 0  # the current default: the leak term is on
    p = save_resolved(r, tmp_path)
    data = tomllib.loads(p.read_text())
    assert data["schema"] == SCHEMA_VERSION >= 3
    assert load_recipe(p) == r and recipe_from_toml_text(p.read_text()) == r

    # a schema-1 output (written before the leak term existed) ran without it
    del data["plan"]["leak_weight"]
    data["schema"] = 1
    import tomli_w

    old = tmp_path / "old.toml"
    old.write_text(tomli_w.dumps(data))
    assert load_recipe(old).plan.leak_weight == 0.0
    assert recipe_from_toml_text(old.read_text()).plan.leak_weight == 0.0
    # schema 1 and 2 outputs planned with the K candidates as one batch, and retries (if any) on every target
    del data["plan"]["candidate_groups"], data["plan"]["retry_max_regions"]
    for v in (1, 2):
        data["schema"] = v
        old.write_text(tomli_w.dumps(data))
        got = load_recipe(old).plan
        assert (got.candidate_groups, got.retry_max_regions) == (1, 0) and r.plan.candidate_groups == 2
    # schema 1-3 outputs ran without the hole term, and their nudge samples (if any) on every target
    assert (r.plan.hole_weight, r.plan.init_nudge_where) == (2.0, "holes") and r.plan.init_nudge > 0
    for k in ("hole_weight", "init_nudge", "init_nudge_where"):
        del data["plan"][k]
    for v in (1, 2, 3):
        data["schema"] = v
        old.write_text(tomli_w.dumps(data))
        got = load_recipe(old).plan
        assert (got.hole_weight, got.init_nudge, got.init_nudge_where) == (0.0, 0.0, "always")
    data["schema"] = 3
    data["plan"]["init_nudge"] = 0.5  # an old row with nudges: they ran on every target
    old.write_text(tomli_w.dumps(data))
    assert (load_recipe(old).plan.init_nudge, load_recipe(old).plan.init_nudge_where) == (0.5, "always")
    del data["plan"]["init_nudge"]
    # schema 1-4 outputs ran without the finisher; one that had it on ran the full twin on every target
    assert (r.plan.finish_stray, r.plan.finish_lift, r.plan.finish_max_regions) == (3, 0.025, 0)
    fin = ("finish_stray", "finish_samples", "finish_lift", "finish_iterations", "finish_max_regions")
    for k in fin:
        del data["plan"][k]
    for v in (1, 4):
        data["schema"] = v
        old.write_text(tomli_w.dumps(data))
        got = load_recipe(old).plan
        assert tuple(getattr(got, k) for k in fin) == (0, 3, 0.0, 0, 0)
    data["plan"]["finish_stray"] = 8  # an old finisher row
    old.write_text(tomli_w.dumps(data))
    assert (load_recipe(old).plan.finish_stray, load_recipe(old).plan.finish_lift) == (8, 0.0)
    del data["plan"]["finish_stray"]
    # schema 5 outputs ran the finisher on one-region targets only, without shares or transfers
    for k in ("finish_share_weight", "finish_transfers"):
        del data["plan"][k]
    data["schema"] = 5
    old.write_text(tomli_w.dumps(data))
    got = load_recipe(old).plan
    assert (got.finish_max_regions, got.finish_share_weight, got.finish_transfers) == (1, 0.0, False)
    assert (r.plan.finish_max_regions, r.plan.finish_share_weight, r.plan.finish_transfers) == (0, 0.1, True)
    # schema 1-6 outputs ran the finisher on a ring at finish_stray and finish_samples
    for k in ("finish_stray_hole", "finish_samples_hole"):
        del data["plan"][k]
    for v in (1, 6):
        data["schema"] = v
        old.write_text(tomli_w.dumps(data))
        got = load_recipe(old).plan
        assert (got.finish_stray_hole, got.finish_samples_hole) == (0, 0)
    assert (r.plan.finish_stray_hole, r.plan.finish_samples_hole) == (8, 3)
    data["plan"]["finish_samples_hole"] = 2  # a schema-6 variant row keeps its own
    data["schema"] = 6
    old.write_text(tomli_w.dumps(data))
    assert load_recipe(old).plan.finish_samples_hole == 2
    del data["plan"]["finish_samples_hole"]
    # schema 1-7 outputs counted and scored the ring's end game against the fitted support
    del data["plan"]["finish_goal_region_hole"]
    for v in (1, 7):
        data["schema"] = v
        old.write_text(tomli_w.dumps(data))
        assert load_recipe(old).plan.finish_goal_region_hole is False
    assert r.plan.finish_goal_region_hole is True
    data["schema"] = 1
    old.write_text(tomli_w.dumps(data))
    # an explicit value in an old file is kept; a hand-written recipe (no schema) gets today's default
    data["plan"]["leak_weight"] = 0.5
    old.write_text(tomli_w.dumps(data))
    assert load_recipe(old).plan.leak_weight == 0.5
    hand = tmp_path / "hand.toml"
    hand.write_text("[plan]\nnum_iters = 3\n")
    assert load_recipe(hand).plan.leak_weight == r.plan.leak_weight

    for bad, needle in ((SCHEMA_VERSION + 1, "newer workbench"), (0, "positive integer"), ("2", "positive")):
        data["schema"] = bad
        old.write_text(tomli_w.dumps(data))
        with pytest.raises(ConfigError, match=needle) as e:
            load_recipe(old)
        assert "\n" not in str(e.value)
