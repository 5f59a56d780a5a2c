"""The method table: every method declares its families, a training function and its stages; a training
stage records exactly the sections its method reads."""

from abshape_cli.methods import METHODS, train_config
from abshape_cli.presets import preset


def test_every_method_declares_families_and_a_train_function():
    from abshape_cli.methods import STAGES, resolve

    for method in METHODS.values():
        assert method.recipes and set(method.recipes) <= {"control", "flag", "car"}
        for recipe in method.recipes.values():
            assert callable(resolve(recipe.train))
            assert recipe.potential is None or callable(resolve(recipe.potential))
            for family_env in {"control": "MountainCar-v0", "flag": "abshape/FlagCollection-Standard-v0",
                               "car": "abshape/CarRacingDiscrete-v0"}.items():
                if family_env[0] in method.recipes:
                    assert set(method.recipes[family_env[0]].upstream(preset(family_env[1]))) <= set(STAGES)


def test_a_training_config_holds_exactly_the_sections_its_method_records():
    config = preset("MountainCar-v0")
    assert set(train_config("dqn", config, 3)) == {"method", "env", "seed", "dqn"}
    assert set(train_config("upsa", config, 3)) == {"method", "env", "seed", "dqn", "shaping"}
    mrl = train_config("mrl", config, 3)
    assert mrl["explore"] == {"partitions": (50, 50), "abstract_states": 0, "names": ("position", "velocity"),
                              "low": (-1.2, -0.07), "high": (0.6, 0.07)}


def test_every_capability_is_a_field_of_the_recipe_and_the_executors_know_no_method():
    """Adding a method is one entry: what its training can do is read from its recipe alone."""
    from pathlib import Path

    import abshape_cli.executors as executors
    from abshape_cli.methods import Recipe

    assert {"resumable", "batched", "potential", "in_driver", "gpu"} <= set(Recipe.__dataclass_fields__)
    source = Path(executors.__file__).read_text()
    assert not any(name in source for name in METHODS)
    assert METHODS["worldmodels"].recipe("abshape/CarRacingDiscrete-v0").in_driver
    assert METHODS["upsa"].recipe("MountainCar-v0").batched
