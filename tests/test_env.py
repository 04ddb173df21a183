"""dp_tutorial.env: faithful to the real Push-T data, the paper's seeds, reward, API and errors."""

import math

import gymnasium as gym
import numpy as np
import pytest

from dp_tutorial import env as pusht
from dp_tutorial.env import GOAL_POSE, PushTEnv, block_keypoints, coverage, render_frame

FAR_AGENT = (60.0, 60.0)


def _episodes(arrays):
    ends = arrays["episode_ends"]
    return list(zip(np.r_[0, ends[:-1]], ends, strict=True))


# ---- real data ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def demo_replays(pusht_arrays):
    """Every demonstration replayed once, from its recorded first state through all its recorded
    actions: ``(first obs, first info, [env.step(a) for each action])`` per episode."""
    state, action = pusht_arrays["state"], pusht_arrays["action"]
    env, replays = PushTEnv(), []
    for start, end in _episodes(pusht_arrays):
        obs, info = env.reset(options={"reset_to_state": state[start]})
        replays.append((obs, info, [env.step(a) for a in action[start:end]]))
    return replays


@pytest.mark.slow
def test_replay_reproduces_recorded_states(pusht_arrays, demo_replays):
    """Recorded actions from the recorded first state give back the recorded states."""
    state = pusht_arrays["state"]
    recorded_contacts = pusht_arrays["n_contacts"][:, 0]
    errors, contacts_agree = [], []
    for (start, end), (obs, info, steps) in zip(_episodes(pusht_arrays), demo_replays,
                                                 strict=True):
        np.testing.assert_allclose(obs[:4], state[start, :4], atol=1e-4)  # placed where asked
        steps = steps[:-1]  # the last action leads past the last recorded state
        replayed = np.stack([s[0] for s in steps])  # (T - 1, 5)
        errors.append(np.abs(replayed[:, :4] - state[start + 1 : end, :4]).max())
        contacts = [info["n_contacts"]] + [s[4]["n_contacts"] for s in steps]
        contacts_agree.append(np.equal(contacts, recorded_contacts[start:end]))
    errors = np.array(errors)
    # n_contacts is the original's ceil(contact points / 10 physics steps): it agrees with the
    # record on 97% of frames (24,806 of 25,581 outside episode 50), and differs only at the
    # first or last step of a contact.
    assert np.concatenate(contacts_agree).mean() > 0.96
    assert len(errors) == 206
    assert np.sum(errors < 0.01) >= 200, np.sort(errors)[-8:]
    if pusht.BUILD_AT_DEFAULT_POSES:  # pymunk <= 7.3: the original's build order replays all
        assert np.sum(errors < 0.001) >= 204, np.sort(errors)[-8:]
        assert np.all(errors < 1.0), np.flatnonzero(errors >= 1.0)
    else:  # pymunk 7.4 solves episode 50's first contacts in another order (env.py's docstring)
        assert set(np.flatnonzero(errors >= 1.0)) <= {50}


@pytest.mark.slow
def test_demonstrations_end_short_of_success(demo_replays):
    """Replayed to their last action, the demonstrations cover a median 0.90 of the goal: only
    7 of 206 pass the 0.95 that counts as success. A policy that succeeds does better than its
    teachers did (docs/results.md); a coverage formula that drifted would move these numbers."""
    final = np.array([steps[-1][4]["coverage"] for _, _, steps in demo_replays])
    assert abs(np.median(final) - pusht.DEMO_END_COVERAGE) < 0.02, np.median(final)
    assert final.min() > 0.85, final.min()  # every demonstration got close
    assert np.sum(final > pusht.SUCCESS_COVERAGE) <= 10, np.sort(final)[-12:]


def test_keypoints_match_recorded_keypoints(pusht_arrays):
    poses = pusht_arrays["state"][:, 2:5].astype(np.float64)
    predicted = np.stack([block_keypoints(p) for p in poses])  # (N, 9, 2)
    error = np.linalg.norm(predicted - pusht_arrays["keypoint"], axis=-1).max(axis=1)  # (N,)
    assert np.median(error) < 0.01
    # 10 of 25,650 recorded frames (episode starts) hold keypoints between state t and t+1.
    assert np.sum(error > 1.0) <= 10, np.sort(error)[-12:]
    assert error.max() < 2.5


def test_keypoint_observation_layout(pusht_arrays):
    state = pusht_arrays["state"][1000].astype(np.float64)
    obs, _ = PushTEnv(obs_type="keypoints").reset(options={"reset_to_state": state})
    assert obs.shape == (20,)
    np.testing.assert_allclose(obs[:18].reshape(9, 2), pusht_arrays["keypoint"][1000], atol=0.05)
    np.testing.assert_allclose(obs[18:], state[:2], atol=1e-6)


def test_render_matches_recorded_images(pusht_arrays, pusht_img):
    """Frames spread over the whole set: 26 stored chunks x 8 frames (whole chunks read once)."""
    state, chunk = pusht_arrays["state"], pusht_img.chunks[0]
    n_chunks = len(state) // chunk
    diffs = []
    for c in np.linspace(0, n_chunks - 1, 26).astype(int):
        images = pusht_img[c * chunk : (c + 1) * chunk]  # (chunk, 96, 96, 3) float32 0..255
        for i in np.linspace(0, chunk - 1, 8).astype(int):
            frame = render_frame(state[c * chunk + i], 96).astype(np.float32)
            diffs.append(np.abs(frame - images[i]).mean())
    assert len(diffs) >= 200
    assert np.mean(diffs) <= 0.5, np.mean(diffs)
    assert np.max(diffs) < 2.0


def test_image_observation(pusht_arrays):
    state = pusht_arrays["state"][500]
    obs, _ = PushTEnv(obs_type="image").reset(options={"reset_to_state": state})
    image = obs["image"]
    assert image.shape == (3, 96, 96) and image.dtype == np.float32
    assert 0.0 <= image.min() and image.max() <= 1.0
    expected = np.moveaxis(render_frame(state, 96), -1, 0) / 255.0  # (96, 96, 3) -> (3, 96, 96)
    np.testing.assert_allclose(image, expected, atol=1e-6)
    np.testing.assert_allclose(obs["agent_pos"], state[:2], atol=1e-3)


# ---- the paper's seeds -------------------------------------------------------------------------


def test_seed_draws_follow_the_original_formula():
    for seed in (100000, 100049, 7):
        rs = np.random.RandomState(seed)
        expected = [rs.randint(50, 450), rs.randint(50, 450), rs.randint(100, 400),
                    rs.randint(100, 400), rs.randn() * 2 * np.pi - np.pi]  # fmt: skip
        obs, _ = PushTEnv().reset(seed=seed)
        np.testing.assert_allclose(obs[:4], expected[:4], atol=1e-6)  # no contact in these
        assert math.isclose(obs[4], expected[4] % (2 * math.pi), abs_tol=1e-9)


def test_legacy_order_moves_the_origin():
    """Legacy sets position then angle: pymunk rotates about the CoG (0, 45), moving the origin."""
    state = np.array([*FAR_AGENT, 300.0, 250.0, 1.0])
    default, _ = PushTEnv().reset(options={"reset_to_state": state})
    legacy, _ = PushTEnv(legacy=True).reset(options={"reset_to_state": state})
    np.testing.assert_allclose(default[2:4], state[2:4], atol=1e-9)
    cog = np.array(pusht.TEE_CENTER_OF_GRAVITY)
    c, s = math.cos(1.0), math.sin(1.0)
    expected = state[2:4] + cog - np.array([[c, -s], [s, c]]) @ cog
    np.testing.assert_allclose(legacy[2:4], expected, atol=1e-9)
    assert math.isclose(legacy[4], default[4])
    # at angle 0 the two orders agree
    zero = state.copy()
    zero[4] = 0.0
    a, _ = PushTEnv().reset(options={"reset_to_state": zero})
    b, _ = PushTEnv(legacy=True).reset(options={"reset_to_state": zero})
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_reset_without_seed_continues_the_stream():
    env = PushTEnv()
    first, _ = env.reset(seed=3)
    second, _ = env.reset()
    assert not np.allclose(first, second)
    again, _ = env.reset(seed=3)
    np.testing.assert_allclose(first, again)


# ---- reward, termination, info -----------------------------------------------------------------


def test_block_on_goal_covers_it_and_terminates():
    env = PushTEnv()
    env.reset(options={"reset_to_state": [*FAR_AGENT, *GOAL_POSE]})
    _, reward, terminated, truncated, info = env.step(np.array(FAR_AGENT))
    assert math.isclose(info["coverage"], 1.0, abs_tol=1e-9)
    assert reward == 1.0 and terminated and not truncated


def test_block_far_from_goal_gives_zero():
    env = PushTEnv()
    env.reset(options={"reset_to_state": [*FAR_AGENT, 400.0, 100.0, 0.0]})
    _, reward, terminated, _, info = env.step(np.array(FAR_AGENT))
    assert info["coverage"] == 0.0 and reward == 0.0 and not terminated


def test_partial_coverage_matches_shapely_of_the_two_boxes():
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    pose = (270.0, 250.0, math.pi / 4 + 0.2)
    goal = unary_union([Polygon(b) for b in pusht.tee_polygons(GOAL_POSE)])
    block = unary_union([Polygon(b) for b in pusht.tee_polygons(pose)])
    expected = goal.intersection(block).area / goal.area
    assert 0.1 < expected < 0.95
    assert math.isclose(coverage(pose), expected, rel_tol=1e-9)
    env = PushTEnv()
    env.reset(options={"reset_to_state": [*FAR_AGENT, *pose]})
    _, reward, terminated, _, info = env.step(np.array(FAR_AGENT))
    assert math.isclose(reward, info["coverage"] / 0.95, rel_tol=1e-9) and not terminated


def test_info_keys_and_contacts():
    env = PushTEnv()
    _, info = env.reset(options={"reset_to_state": [200.0, 330.0, 200.0, 250.0, 0.0]})
    assert set(info) >= {"pos_agent", "vel_agent", "block_pose", "goal_pose", "n_contacts",
                         "coverage"}  # fmt: skip
    _, _, _, _, info = env.step(np.array([200.0, 250.0]))  # push up into the bar's top edge
    assert info["n_contacts"] > 0
    assert info["block_pose"][1] < 250.0  # pushed
    _, _, _, _, info = env.step(np.array(FAR_AGENT) + 400)
    _, _, _, _, info = env.step(np.array(FAR_AGENT) + 400)
    assert info["n_contacts"] == 0


# ---- API and errors ----------------------------------------------------------------------------


@pytest.mark.parametrize("obs_type", ["state", "keypoints", "image"])
def test_gymnasium_make_and_time_limit(obs_type):
    env = gym.make("dp_tutorial/PushT-v0", obs_type=obs_type)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
    assert steps == 300 or terminated  # TimeLimit(300) from the registration
    assert truncated == (steps == 300 and not terminated)


@pytest.mark.filterwarnings("ignore:.*(symmetric and normalized|alternative render modes)")
def test_env_checker_passes():
    from gymnasium.utils.env_checker import check_env

    check_env(PushTEnv(), skip_render_check=False)
    check_env(PushTEnv(obs_type="image"), skip_render_check=True)


def test_render_sizes_and_action_marker():
    env = PushTEnv()
    env.reset(options={"reset_to_state": [*FAR_AGENT, *GOAL_POSE]})
    assert env.render().shape == (96, 96, 3)
    env.step(np.array([400.0, 400.0]))
    plain = render_frame(env._physics.state, 256)
    marked = env.render(size=256)
    assert marked.shape == (256, 256, 3) and marked.dtype == np.uint8
    changed = np.argwhere(np.any(marked != plain, axis=2))
    assert len(changed) > 0 and np.all(np.abs(changed.mean(0) - 400 / 512 * 256) < 3)


@pytest.mark.parametrize("bad", [[np.nan, 1.0], [1.0, np.inf], [1.0, 2.0, 3.0], [[1.0, 2.0]], []])
def test_bad_action_raises(bad):
    env = PushTEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array(bad))


@pytest.mark.parametrize("bad", [[1.0, 2.0, 3.0, 4.0], [1.0] * 6, [1.0, 2.0, 3.0, 4.0, np.nan]])
def test_bad_reset_state_raises(bad):
    with pytest.raises(ValueError, match="reset_to_state"):
        PushTEnv().reset(options={"reset_to_state": bad})


def test_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        PushTEnv().step(np.array([1.0, 2.0]))


def test_bad_constructor_arguments_raise():
    with pytest.raises(ValueError, match="obs_type"):
        PushTEnv(obs_type="pixels")
    with pytest.raises(ValueError, match="render_size"):
        PushTEnv(render_size=0)


def test_actions_are_clipped_to_the_action_space():
    """A target far outside the workspace acts as the nearest point inside it: the agent stays
    in the observation space and the frame still draws."""
    far, clipped = PushTEnv(obs_type="image"), PushTEnv(obs_type="image")
    start = {"reset_to_state": [256.0, 256.0, 100.0, 400.0, 0.0]}
    far.reset(options=start)
    clipped.reset(options=start)
    for _ in range(30):
        obs, *_ = far.step(np.array([1e9, -1e9]))
        expected, *_ = clipped.step(np.array([512.0, 0.0]))
    np.testing.assert_array_equal(obs["agent_pos"], expected["agent_pos"])
    assert far.observation_space.contains(obs)
    assert far.render(size=128).shape == (128, 128, 3)


def test_to_body_frame_inverts_placing_a_body():
    from dp_tutorial.env import to_body_frame, to_world_frame

    pose = (300.0, 120.0, 2.1)
    local = np.array([[0.0, 120.0], [-15.0, 30.0], [60.0, 0.0]])
    np.testing.assert_allclose(to_body_frame(to_world_frame(local, pose), pose), local, atol=1e-9)
    assert to_body_frame([[300.0, 120.0]], pose) == pytest.approx(np.zeros((1, 2)))
