"""experiments/sweep_ceiling.py: the scripted lane sweep covers what it is reported to cover."""

import pytest

from mamecs.envs.config import ExplorationConfig


def test_the_lane_sweep_covers_far_more_than_random_on_an_open_map(sweep):
    config = ExplorationConfig.explore4(n_obstacles_initial=0, obstacle_schedule=((1, 0),))
    route = sweep.lane_waypoints(config, 1.0)
    assert (route >= config.exploration_radius - 1e-9).all()
    assert (route <= config.map_size / 2).all()  # inside the corner's quadrant
    rate = sweep.sweep_episode(config, 2, lane_scale=1.0, reach=0.04, seed=0)["exploration_rate"]
    # Uniform random moves cover about 0.48 of this open map; the sweep about 0.80.
    assert (rate > 0.75).all()


def test_a_sweep_without_spacing_or_reach_is_refused(sweep):
    config = ExplorationConfig.explore4()
    with pytest.raises(ValueError, match="lane_scale"):
        sweep.lane_waypoints(config, 0.0)
    with pytest.raises(ValueError, match="reach"):
        sweep.sweep_episode(config, 1, lane_scale=1.0, reach=-0.1, seed=0)
