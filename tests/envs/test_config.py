import pytest

from mamecs.envs import ExplorationConfig, ExplorationEnv


def test_defaults_follow_the_spec():
    config = ExplorationConfig()
    assert config.exploration_radius == 0.04 and config.body_radius == 0.04
    assert config.n_agents_max == 16 and config.max_steps == 60 and config.lifetime == 60
    assert config.obstacle_schedule == ((20, 4), (10, 2), (5, 1))
    assert config.collision_reward == -10.0
    assert config.max_speed * config.dt == pytest.approx(1.5 * config.exploration_radius)
    assert config.arrival_points()[0] == pytest.approx((0.08, 0.08))
    assert ExplorationConfig.explore4().n_agents_max == 4


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("exploration_radius", 0.0),
        ("body_radius", -1.0),
        ("n_agents_max", 0),
        ("n_agents_initial", 5),
        ("arrivals_per_wave", 5),
        ("action_type", "teleport"),
        ("overlap_with", "nobody"),
        ("progress", 1.5),
        ("patch_size", 4),
        ("damping", 1.0),
        ("obstacle_schedule", ((0, 1),)),
        ("max_steps", 0),
        ("coverage_r2", 1.0),
        ("raster_resolution", 4000),
    ],
)
def test_invalid_values_name_the_key(key, value):
    with pytest.raises(ValueError, match=key):
        ExplorationConfig.from_overrides(**{key: value})


def test_unknown_keys_are_rejected_by_name():
    with pytest.raises(ValueError, match="n_agent_max"):
        ExplorationConfig.from_overrides(n_agent_max=3)
    with pytest.raises(ValueError, match="lifetme"):
        ExplorationEnv(lifetme=3)


def test_obstacle_capacity_covers_every_stage():
    config = ExplorationConfig()
    assert config.obstacle_capacity == 4 + max(4 * (59 // 20), 2 * (59 // 10), 1 * (59 // 5))
