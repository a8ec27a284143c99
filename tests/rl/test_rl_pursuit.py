"""The PettingZoo facade, its rendering and GIF writing."""

import warnings

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

from rl import pursuit
from rl.render import write_gif


@pytest.fixture
def make(rules):
    def _make(**kw):
        kw.setdefault("rules", rules)
        return pursuit.parallel_env(**kw)

    return _make


@pytest.mark.parametrize(
    "kw",
    [
        dict(grid_size=10),
        dict(grid_size=(5, 8), n_prey=2, prey_mode="F"),
        dict(grid_size=(3, 4), n_predators=4, n_prey=1),
    ],
)
def test_parallel_api(make, kw):
    env = make(**kw)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*ignores unknown options.*")
        parallel_api_test(env, num_cycles=1000)


def test_parallel_seed(make):
    parallel_seed_test(lambda: make(grid_size=(5, 8)), num_cycles=1000)
    parallel_seed_test(lambda: make(grid_size=(6, 6), prey_mode="F"), num_cycles=1000)


@pytest.mark.filterwarnings("ignore:.*ignores unknown options")
def test_aec_api(rules):
    api_test(pursuit.env(rules=rules, grid_size=(5, 8)), num_cycles=1000)
    api_test(pursuit.env(rules=rules, grid_size=7, n_predators=2, n_prey=2), num_cycles=1000)


def test_factories_and_attributes(make, rules):
    env = make(grid_size=(5, 8), max_steps=100)
    assert env.possible_agents == ["predator_0", "predator_1", "predator_2"]
    assert env.action_names == list(rules.action_names)
    assert env.action_space("predator_0").n == rules.n_actions
    assert env.observation_space("predator_1").shape == (9,)
    assert isinstance(pursuit.raw_env(rules=rules), pursuit.PursuitParallelEnv)
    aec = pursuit.env(rules=rules)
    assert isinstance(aec.unwrapped, pursuit.PursuitParallelEnv) and hasattr(aec, "agent_iter")
    obs, infos = env.reset(seed=3)
    assert set(obs) == set(infos) == set(env.agents)
    for agent in env.agents:
        m = infos[agent]["action_mask"]
        assert m.dtype == np.int8 and m.shape == (rules.n_actions,)
        assert env.observation_space(agent).contains(obs[agent])
    assert env.state().shape == env.state_space.shape


def test_positions_infos_and_exact_placement(make, rules):
    env = make(grid_size=(5, 8), prey_mode="F")
    opts = {"predators": [(0, 1), (1, 0), (4, 7)], "prey": [(0, 0)]}
    obs, infos = env.reset(seed=0, options=opts)
    assert env.positions() == {"predator_0": (0, 1), "predator_1": (1, 0), "predator_2": (4, 7), "prey_0": (0, 0)}
    up, stay = rules.action_index("up"), rules.action_index("stay")
    assert infos["predator_0"]["action_mask"][up] == 0  # off the grid
    obs, rew, term, trunc, infos = env.step({"predator_0": up, "predator_1": stay, "predator_2": stay})
    assert infos["predator_0"]["illegal"] and not infos["predator_1"]["illegal"]
    assert infos["predator_0"]["captured"] == [0]  # corner prey: two predators suffice
    assert all(term.values()) and not any(trunc.values()) and env.agents == []
    parts = infos["predator_2"]["reward_parts"]
    assert set(parts) == {c.name for c in rules.rewards}
    assert rew["predator_2"] == pytest.approx(sum(parts.values()))
    assert rew["predator_2"] == pytest.approx(rules.reward_value("step") + rules.reward_value("capture"))
    assert env.prey_alive == {"prey_0": False}
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_bad_arguments(make):
    with pytest.raises(ValueError, match="render_mode"):
        make(render_mode="human")
    env = make()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown agent"):
        env.step({"pursuer_0": 0})
    with pytest.raises(ValueError, match="outside"):
        env.reset(options={"predators": [(0, 0), (1, 1), (10, 0)]})


def test_ansi_render(make, rules):
    env = make(grid_size=(3, 5), n_prey=2, render_mode="ansi", prey_mode="F")
    env.reset(options={"predators": [(0, 0), (2, 4), (1, 2)], "prey": [(1, 2), (0, 4)]})
    assert env.render() == "0 . . . e\n. . * . .\n. . . . 1"
    assert make().render() is None


def test_rgb_render_and_gif(make, rules, tmp_path):
    from PIL import Image

    env = make(grid_size=(4, 6), render_mode="rgb_array", cell_size=10, prey_mode="R")
    env.reset(seed=1)
    frames = [env.render()]
    assert frames[0].shape == (41, 61, 3) and frames[0].dtype == np.uint8
    rng = np.random.default_rng(0)
    while env.agents and len(frames) < 30:
        env.step({a: int(rng.integers(rules.n_actions)) for a in env.agents})
        frames.append(env.render())
    # the images show the agents where positions() says they are
    pos = env.positions()
    r, c = pos["predator_0"]
    assert tuple(frames[-1][r * 10 + 5, c * 10 + 5]) == (40, 90, 220)
    distinct = [frames[0]] + [f for prev, f in zip(frames, frames[1:]) if not np.array_equal(prev, f)]
    path = write_gif(frames, tmp_path / "sub" / "episode.gif", fps=8)
    with Image.open(path) as im:
        assert im.is_animated and im.n_frames == len(distinct)
        total = 0
        for i in range(im.n_frames):
            im.seek(i)
            total += im.info["duration"]
    assert total == pytest.approx(len(frames) * 125, abs=10 * len(frames))
    with pytest.raises(ValueError):
        write_gif([], tmp_path / "x.gif")


def test_an_action_that_is_not_an_index_of_the_action_space_is_refused_naming_the_agent(make):
    """2.5 was played as 2 (left); 7 was refused as 'actions must be in [0, 5), got values in [4, 7]' (the
    others' stays included, no agent named). A numpy integer, or a one-element array of one, is an action."""
    env = make(grid_size=5)
    env.reset(seed=0)
    for bad in (2.5, 7, -1, None, True, "2", [1, 2]):
        with pytest.raises(ValueError, match=r"the action of predator_1 must be an int in \[0, 5\)"):
            env.step({"predator_0": 4, "predator_1": bad})
    before = env.positions()["predator_0"]
    env.step({"predator_0": np.array([3]), "predator_1": np.int64(4), "predator_2": np.array(4)})
    assert env.positions()["predator_0"] in (before, (before[0], before[1] + 1))
