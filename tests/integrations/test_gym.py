"""The gymnasium interface (`blimpjax.integrations.gym`): the env contract, spaces, seeding, equality with
`BlimpEnv.step`, the vector env's same-step auto-reset, and the registered ids.

Compiled functions are cached per config inside `blimpjax.integrations.gym`, so every env of one preset in
this module shares one compilation (the paper preset's step, vector step and reference step, and
the full preset's step are the four programs compiled here).
"""

import os
import warnings

import gymnasium
import jax
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

from blimpjax.envs.blimp import BlimpEnv
from blimpjax.envs.config import PAPER_SERVO, EnvConfig
from blimpjax.integrations.gym import ENV_IDS, STEP_INFO, BlimpGymEnv, BlimpVectorEnv

IDLE = 0


@pytest.fixture(scope="module")
def paper_env():
    return BlimpGymEnv()


@pytest.fixture(scope="module")
def full_env():
    return BlimpGymEnv("full")


def _gym_warnings(caught) -> list[str]:
    messages = [str(w.message) for w in caught]
    # check_env on a wrapped env always says it is wrapped; that is what the second call checks.
    return [m for m in messages if "WARN" in m and "is different from the unwrapped version" not in m]


@pytest.mark.parametrize("preset", ["paper", "full"])
def test_check_env_passes_unwrapped_and_with_make_wrappers(preset):
    env = gymnasium.make(f"blimpjax/Blimp-{preset}-v0")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
        check_env(env)  # PassiveEnvChecker + OrderEnforcing, as gymnasium.make gives it
    assert _gym_warnings(caught) == []


def test_spaces_are_the_papers():
    obs = spaces.Box(-1.0, 1.0, (10,), np.float32)
    for preset, n, k in (("paper", 7, 3), ("full", 9, 4)):
        discrete = BlimpGymEnv(preset)
        assert discrete.observation_space == obs
        assert discrete.action_space == spaces.Discrete(n)
        continuous = BlimpGymEnv(preset, continuous=True)
        assert continuous.action_space == spaces.Box(-1.0, 1.0, (k,), np.float32)
        assert continuous.action_space.shape == (BlimpEnv(continuous.config).action_size,)
        assert not discrete.config.auto_reset and discrete.config.preset == preset


def test_reset_and_steps_are_deterministic_for_a_seed(paper_env):
    actions = np.random.default_rng(0).integers(0, 7, 25)

    def rollout(seed):
        obs, info = paper_env.reset(seed=seed)
        out = [(obs, info["distance_m"])]
        for a in actions:
            obs, reward, terminated, truncated, info = paper_env.step(int(a))
            out.append((obs, reward, terminated, truncated, info["distance_m"], info["reward_track"]))
        return out

    first, second, other = rollout(11), rollout(11), rollout(12)
    for a, b in zip(first, second, strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
    assert not np.array_equal(first[0][0], other[0][0])
    # Unseeded resets continue the seeded generator: the same sequence after the same seed.
    paper_env.reset(seed=3)
    o1, _ = paper_env.reset()
    paper_env.reset(seed=3)
    o2, _ = paper_env.reset()
    np.testing.assert_array_equal(o1, o2)


ULPS = 0 if "xla_backend_optimization_level=0" not in os.environ.get("XLA_FLAGS", "") else 2


@pytest.mark.exact_codegen  # two programs compared bit for bit (tests/conftest.py)
def test_trajectory_equals_blimpenv_step_exactly(paper_env):
    """Same key, same actions: the gym env returns what jitted BlimpEnv.step computes, to the last bit
    at XLA's default optimisation level. The packed gym step is another XLA program, and at the
    suite's level 0 (conftest.py) LLVM may round its float scalars differently in the last bit."""
    ref = BlimpEnv(EnvConfig(auto_reset=False))
    reset, step = jax.jit(ref.reset), jax.jit(ref.step)
    obs, info = paper_env.reset(seed=5)
    state = reset(paper_env.episode_key)
    np.testing.assert_array_equal(obs, np.asarray(state.obs))
    np.testing.assert_array_equal(info["target_ned"], np.asarray(state.info["target_ned"]))
    actions = np.random.default_rng(1).integers(0, 7, 40)
    for a in actions:
        obs, reward, terminated, truncated, info = paper_env.step(int(a))
        state = step(state, np.int32(a))
        np.testing.assert_array_equal(obs, np.asarray(state.obs))
        np.testing.assert_array_max_ulp(np.float32(reward), np.asarray(state.reward), maxulp=ULPS)
        assert terminated == bool(state.metrics["crashed"]) and truncated == bool(state.info["truncation"])
        for name in STEP_INFO:
            np.testing.assert_array_max_ulp(
                np.float32(info[name]), np.asarray(state.metrics[name]), maxulp=ULPS
            )
        assert info["steps"] == int(state.info["steps"])
    # The brax state the env holds is the same state.
    held = paper_env.state
    for a, b in zip(jax.tree.leaves(held), jax.tree.leaves(state), strict=True):
        if np.issubdtype(np.asarray(a).dtype, np.floating):
            np.testing.assert_array_max_ulp(np.asarray(a), np.asarray(b), maxulp=ULPS)
        else:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # A reset from an explicit key is BlimpEnv.reset(key).
    key = jax.random.PRNGKey(42)
    obs, _ = paper_env.reset(options={"key": key})
    np.testing.assert_array_equal(obs, np.asarray(reset(key).obs))


def test_episode_truncates_at_episode_steps(paper_env):
    paper_env.reset(seed=0)
    for i in range(400):
        _, _, terminated, truncated, info = paper_env.step(IDLE)
        assert not terminated
        assert truncated == (i == 399)
    assert info["steps"] == 400 and info["episode_steps"] == 400


def test_ground_contact_terminates(full_env):
    """A heavy blimp of the full preset (buoyancy < 0.85) sinks to the ground at idle: terminated, not
    truncated."""
    seed = next(s for s in range(100) if full_env.reset(seed=s)[1]["conditions"]["buoyancy"] < 0.85)
    obs, info = full_env.reset(seed=seed)
    assert info["conditions"]["buoyancy"] < 0.85 and info["conditions"]["wind"].shape == (3,)
    for _ in range(400):
        obs, reward, terminated, truncated, info = full_env.step(IDLE)
        if terminated or truncated:
            break
    assert terminated and not truncated and info["crashed"] == 1.0
    assert info["steps"] < 400 and obs in full_env.observation_space


def test_bad_arguments_are_clear_errors(paper_env):
    with pytest.raises(ValueError, match="unknown preset 'nope'"):
        BlimpGymEnv("nope")
    with pytest.raises(ValueError, match="unknown preset"):
        BlimpVectorEnv(2, preset="nope")
    with pytest.raises(ValueError, match="unknown preset"):
        gymnasium.make("blimpjax/Blimp-paper-v0", preset="Paper")
    with pytest.raises(ValueError, match="contradicts"):
        BlimpGymEnv("full", config=EnvConfig())
    with pytest.raises(ValueError, match="render_mode"):
        BlimpGymEnv(render_mode="human")
    with pytest.raises(ValueError, match="w_track"):
        BlimpGymEnv(w_track=-1.0)
    paper_env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be an integer in \[0, 7\)"):
        paper_env.step(7)


def test_registered_ids_make_the_right_envs(paper_env):
    assert set(ENV_IDS) <= set(gymnasium.registry)
    expected = {
        "blimpjax/Blimp-paper-v0": spaces.Discrete(7),
        "blimpjax/Blimp-full-v0": spaces.Discrete(9),
        "blimpjax/Blimp-paper-continuous-v0": spaces.Box(-1.0, 1.0, (3,), np.float32),
        "blimpjax/Blimp-full-continuous-v0": spaces.Box(-1.0, 1.0, (4,), np.float32),
    }
    for env_id, action_space in expected.items():
        env = gymnasium.make(env_id)
        assert isinstance(env.unwrapped, BlimpGymEnv) and env.action_space == action_space
        # the env truncates itself at EnvConfig.episode_steps
        assert env.spec.max_episode_steps is None
    # EnvConfig overrides
    env = gymnasium.make("blimpjax/Blimp-full-v0", w_progress=0.5, obs_noise_std=0.0)
    assert float(env.unwrapped.config.w_progress) == 0.5 and float(env.unwrapped.config.obs_noise_std) == 0.0
    env = gymnasium.make("blimpjax/Blimp-paper-v0", render_mode="ansi")
    obs, _ = env.reset(seed=0)  # paper_env's config: its compiled functions, no compilation here
    env.step(IDLE)
    assert obs.shape == (10,) and "distance" in env.render()
    vec = gymnasium.make_vec("blimpjax/Blimp-paper-v0", num_envs=3)
    assert isinstance(vec.unwrapped, BlimpVectorEnv) and vec.num_envs == 3


@pytest.fixture(scope="module")
def vector_env():
    return BlimpVectorEnv(num_envs=4)


def test_vector_env_shapes_and_seeding(vector_env):
    env = vector_env
    assert env.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
    assert env.action_space == spaces.MultiDiscrete([7] * 4)
    assert env.observation_space.shape == (4, 10) and env.single_observation_space.shape == (10,)
    obs, info = env.reset(seed=2)
    again, _ = env.reset(seed=2)
    np.testing.assert_array_equal(obs, again)
    assert obs.shape == (4, 10) and obs.dtype == np.float32 and obs in env.observation_space
    assert len({tuple(row) for row in info["target_ned"]}) == 4  # four different targets
    env.action_space.seed(0)
    obs, rewards, terminations, truncations, info = env.step(env.action_space.sample())
    assert obs.shape == (4, 10) and rewards.shape == (4,) and rewards.dtype == np.float32
    assert terminations.dtype == bool and truncations.dtype == bool and not (terminations | truncations).any()
    assert all(info[name].shape == (4,) for name in STEP_INFO) and "final_obs" not in info


def test_vector_env_matches_single_envs(vector_env, paper_env):
    """Env i of the vector env flies env i's episode: reset key = split(reset key, num_envs)[i]."""
    obs, _ = vector_env.reset(seed=9)
    keys = jax.random.split(vector_env.reset_key, 4)
    actions = np.random.default_rng(2).integers(0, 7, (10, 4))
    vec_obs = [obs]
    for a in actions:
        vec_obs.append(vector_env.step(a)[0])
    for i in range(4):
        single = [paper_env.reset(options={"key": keys[i]})[0]]
        single += [paper_env.step(int(a))[0] for a in actions[:, i]]
        # vmap batches the small matrix products, so agreement is to float32 rounding, not bits.
        np.testing.assert_allclose(np.stack(single), np.stack(vec_obs)[:, i], atol=1e-4)


def test_vector_env_same_step_autoreset(vector_env):
    env = vector_env
    env.reset(seed=4)
    for _ in range(399):
        _, _, terminations, truncations, info = env.step(np.zeros(4, np.int64))
        assert not (terminations | truncations).any()
    obs, rewards, terminations, truncations, info = env.step(np.zeros(4, np.int64))
    # All four spawned together and none crashed: all truncate at step 400, and start again in this step.
    assert truncations.all() and not terminations.any()
    assert info["_final_obs"].all() and info["_final_info"].all()
    final_obs = np.stack(info["final_obs"])
    assert final_obs.shape == (4, 10) and final_obs.dtype == np.float32 and final_obs in env.observation_space
    # A fresh episode: actuators idle (the paper's servo at its fixed angle), noise-free.
    np.testing.assert_array_equal(obs[:, :5], np.tile([0.0, 0.0, np.float32(PAPER_SERVO), 0.0, 0.0], (4, 1)))
    assert not np.allclose(final_obs, obs)
    np.testing.assert_array_equal(info["final_info"]["episode_steps"], 400.0)
    assert info["final_info"]["is_success"].dtype == bool
    # The next step continues the new episodes.
    _, _, terminations, truncations, info = env.step(np.zeros(4, np.int64))
    assert not (terminations | truncations).any() and "final_obs" not in info
    np.testing.assert_array_equal(info["episode_steps"], 1.0)


# ----------------------------------------------------------------------------------------------
# render_mode="rgb_array" (blimpjax.integrations.render.FlightView, matplotlib Agg)
# ----------------------------------------------------------------------------------------------


def _red_pixels(frame: np.ndarray) -> int:
    """Pixels near matplotlib's tab:red (214, 39, 40): the target's star and success sphere."""
    return int(np.sum(np.all(np.abs(frame.astype(int) - (214, 39, 40)) < 30, axis=-1)))


def test_rgb_array_draws_the_flight_in_render_only(paper_env, monkeypatch):
    from blimpjax.integrations import render

    draws = []
    original = render.FlightView.draw_panels

    def counted(self, *args, **kwargs):
        draws.append(1)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(render.FlightView, "draw_panels", counted)
    env = gymnasium.make("blimpjax/Blimp-paper-v0", render_mode="rgb_array")  # paper_env's compilation
    obs, _ = env.reset(seed=3)
    plain_obs, _ = paper_env.reset(seed=3)
    first = env.render()
    assert first.shape == (360, 480, 3) and first.dtype == np.uint8
    assert _red_pixels(first) > 20 and len(np.unique(first.reshape(-1, 3), axis=0)) > 20
    for _ in range(6):  # the same flight as an unrendered env's, and no drawing in step()
        obs, reward, *_ = env.step(1)
        plain_obs, plain_reward, *_ = paper_env.step(1)
        np.testing.assert_array_equal(obs, plain_obs)
        assert reward == plain_reward
    assert len(draws) == 1
    last = env.render()
    assert len(draws) == 2 and last.shape == first.shape and not np.array_equal(first, last)
    north_east = paper_env.state.pipeline_state.position_ned[:2]
    np.testing.assert_allclose(env.unwrapped._trail[-1][[1, 0]], north_east)  # ENU east, north
    env.close()


def test_check_env_and_record_video_with_rgb_array(paper_env, tmp_path):
    import imageio
    from gymnasium.wrappers import RecordVideo

    env = gymnasium.make("blimpjax/Blimp-paper-v0", render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert _gym_warnings(caught) == []
    video = RecordVideo(env, str(tmp_path), step_trigger=lambda step: step == 0, video_length=5)
    video.reset(seed=0)
    for _ in range(8):
        video.step(IDLE)
    video.close()
    files = sorted(tmp_path.glob("*.mp4"))
    assert len(files) == 1
    reader = imageio.get_reader(files[0], "ffmpeg")
    frames = [frame for frame in reader]
    reader.close()
    # the reset's frame and video_length steps' (gymnasium stops after more than video_length frames)
    assert len(frames) == 6 and frames[0].shape[:2] == (360, 480)
