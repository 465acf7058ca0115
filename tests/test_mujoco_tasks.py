"""MuJoCo tasks (function_approx.mujoco_tasks): the LQR expert and the other behaviour policies of
InvertedPendulum-v5, datasets in Minari's format (made, read by minari.load_dataset, listed,
never overwritten), the arrays of a Batch, and ``exactrl dataset make|list``.

Every test points MINARI_DATASETS_PATH at its tmp_path (never ~/.minari)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import minari
import numpy as np
import pytest

from exactrl.errors import InvalidInputError
from function_approx import mujoco_tasks as mt

IP = "mujoco:InvertedPendulum-v5"
#: ``medium`` over 20 episodes, seed 0: 264.9 +- 21.8, every episode in 230 - 297 (measured).
MEDIUM_RANGE = (230.0, 300.0)


@pytest.fixture(autouse=True)
def _minari_root(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    yield
    assert os.environ.get("MINARI_DATASETS_PATH", "").startswith(str(tmp_path)), "left tmp_path"


# ----------------------------------------------------------------------------------- policies
def test_linearization_predicts_the_envs_step():
    """Oracle: gymnasium's own step (env.set_state, env.step: frame_skip MuJoCo steps, not the
    fresh MjData of linearize) from small random offsets of the upright rest state z*; the error
    of z* + A delta + B a is of higher order: it falls at least ~4x when (delta, a) halves
    (measured: 8x, third order, the dynamics being odd about z*). z* is a rest state of the
    env: a step from it with a = 0 stays there."""
    A, B = mt.linearize(IP)
    z_star = mt.upright_state(IP)
    env = mt.make_env(IP)
    env.reset(seed=0)
    env.unwrapped.set_state(z_star[:2], z_star[2:])
    assert np.abs(env.step(np.zeros(1, np.float32))[0] - z_star).max() < 1e-12
    direction = np.random.default_rng(0).standard_normal(5)
    errors = []
    for scale in (1e-2, 5e-3):
        delta, a = scale * direction[:4], (scale * direction[4:]).astype(np.float32)
        z = z_star + delta
        env.unwrapped.set_state(z[:2], z[2:])
        next_z = env.step(a)[0]
        errors.append(np.abs(next_z - (z_star + A @ delta + B @ a)).max())
    assert errors[0] < 1e-3 * 1e-2, errors  # against a response of ~1e-2 (measured 4e-6)
    assert errors[0] / errors[1] > 3.5, errors  # at least quadratic: a true derivative
    assert np.abs(np.linalg.eigvals(A)).max() > 1  # upright is unstable uncontrolled


def test_lqr_gain_is_the_limit_of_the_riccati_recursion():
    """Oracle: the finite-horizon Riccati recursion P <- Q + A'P(A - BK), iterated to its fixed
    point, gives the same gain as scipy's solve_discrete_are."""
    A, B = mt.linearize(IP)
    Q, R = np.diag(mt.LQR_COSTS[0]), np.array([[mt.LQR_COSTS[1]]])
    P = Q.copy()
    for _ in range(20000):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    np.testing.assert_allclose(mt.lqr_gain(), K, rtol=1e-8, atol=0)
    assert np.abs(np.linalg.eigvals(A - B @ K)).max() < 1


def test_expert_scores_the_time_limit_and_random_is_low():
    expert = mt.rollouts(IP, mt.behavior_policy("expert"), 3, seed=1)
    assert expert.returns.tolist() == [1000.0] * 3
    assert expert.truncated.sum() == 3 and not expert.terminated.any()
    random = mt.rollouts(IP, mt.behavior_policy("random"), 20, seed=0)
    # reward is 1{not terminated}: recomputed from the pole angle of next_obs (|theta| <= 0.2)
    np.testing.assert_array_equal(random.reward, np.abs(random.next_obs[:, 1]) <= 0.2)
    assert random.returns.mean() < 20 and random.terminated.sum() == 20
    assert np.all(np.abs(random.action) <= 3.0)


def test_medium_balances_until_the_cart_hits_the_rail():
    data = mt.rollouts(IP, mt.behavior_policy("medium"), 20, seed=0)
    low, high = MEDIUM_RANGE
    assert low <= data.returns.min() and data.returns.max() <= high, data.returns
    # angle-only PD: a = 10 theta + 2 theta_dot (clipped), the cart ignored
    expected = np.clip(10.0 * data.obs[:, 1] + 2.0 * data.obs[:, 3], -3, 3)
    np.testing.assert_allclose(data.action[:, 0], expected, rtol=1e-6, atol=1e-6)
    ends = data.next_obs[data.terminated]
    assert len(ends) == 20 and np.all(np.abs(ends[:, 0]) > 0.99)  # the rail ends at |x| = 1


def test_reference_returns_are_what_the_stated_measurement_gives():
    assert mt.measure_reference_returns(IP) == mt.REFERENCE_RETURNS["InvertedPendulum-v5"]
    assert mt.reference_returns(IP) == mt.REFERENCE_RETURNS["InvertedPendulum-v5"]
    low, high = mt.reference_returns(IP)
    assert mt.normalized_score(IP, (low + high) / 2) == pytest.approx(50.0, abs=1e-12)


def test_policy_noise_is_seeded_and_gaussian():
    noisy = mt.behavior_policy("medium", noise=0.1)
    a = mt.rollouts(IP, noisy, 2, seed=3)
    b = mt.rollouts(IP, noisy, 2, seed=3)
    np.testing.assert_array_equal(a.action, b.action)
    clean = np.clip(10.0 * a.obs[:, 1] + 2.0 * a.obs[:, 3], -3, 3)
    inside = np.abs(clean) < 2.5  # away from the clip
    residual = a.action[inside, 0] - clean[inside]
    assert abs(residual.std() - 0.1) < 0.02 and abs(residual.mean()) < 0.02
    with pytest.raises(InvalidInputError, match="needs rng"):
        noisy(a.obs[0])


# ----------------------------------------------------------------------------------- datasets
def test_make_dataset_is_read_by_minari_and_matches_the_rollouts(tmp_path):
    did = mt.make_dataset(IP, "medium", 3, seed=5)
    assert did == "exactrl/invertedpendulum/medium-v0"
    minari_data = minari.load_dataset(did)
    direct = mt.rollouts(IP, mt.behavior_policy("medium"), 3, seed=5)
    assert minari_data.total_steps == len(direct) and minari_data.total_episodes == 3
    episodes = list(minari_data.iterate_episodes())
    np.testing.assert_array_equal(
        np.concatenate([e.observations[:-1] for e in episodes]).astype(np.float32), direct.obs
    )
    np.testing.assert_array_equal(np.concatenate([e.rewards for e in episodes]), direct.reward)
    data = mt.load_dataset(did)
    for name in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode"):
        np.testing.assert_array_equal(getattr(data, name), getattr(direct, name), err_msg=name)
    meta = minari_data.storage.metadata
    assert (meta["ref_min_score"], meta["ref_max_score"]) == mt.reference_returns(IP)
    ours = meta["exactrl"]
    assert ours["policy"] == {"medium": mt.behavior_policy("medium").params()}
    assert ours["seed"] == 5 and ours["episodes"] == 3 and ours["transitions"] == len(direct)
    assert ours["env_seeds"] == direct.metadata["env_seeds"]
    assert ours["mean_return"] == pytest.approx(direct.returns.mean(), abs=1e-12)
    assert ours["std_return"] == pytest.approx(direct.returns.std(), abs=1e-12)
    assert {k: data.metadata[k] for k in ours} == ours  # load_dataset round-trips it
    # the normalized score by Minari's own route, from the stored reference scores
    score = minari.get_normalized_score(minari_data, direct.returns)
    np.testing.assert_allclose(100 * score, mt.normalized_score(IP, direct.returns), atol=1e-12)
    assert [row["id"] for row in mt.list_datasets()] == [did]
    row = mt.list_datasets()[0]
    assert row["transitions"] == len(direct) and row["quality"] == "medium"
    assert row["path"] == str(tmp_path / "minari" / did)


def test_medium_expert_is_medium_then_expert_from_one_generator():
    did = mt.make_dataset(IP, "medium-expert", 3, seed=2, name="ip-me")
    assert did == "ip-me-v0"
    data = mt.load_dataset("ip-me")  # found without its version
    first = mt.rollouts(IP, mt.behavior_policy("medium"), 2, seed=2)
    assert data.returns[:2].tolist() == first.returns.tolist() and data.returns[2] == 1000.0
    # medium and expert draw nothing but the reset seeds: one stream of 3 draws
    seeds = np.random.default_rng(2).integers(2**31, size=3).tolist()
    assert data.metadata["env_seeds"] == seeds
    assert data.metadata["episodes_per_policy"] == {"medium": 2, "expert": 1}


def test_batch_arrays_shapes_and_discount_at_terminals():
    mt.make_dataset(IP, "random", 4, seed=0, name="r")
    mt.make_dataset(IP, "expert", 1, seed=0, name="e")
    for name in ("r", "e"):
        data = mt.load_dataset(name)
        arrays = mt.batch_arrays(data, 0.99)
        assert set(arrays) == {
            "obs",
            "action",
            "reward",
            "next_obs",
            "discount",
            "init_obs",
            "init_weight",
        }
        N, E = len(data), data.num_episodes
        assert arrays["obs"].shape == arrays["next_obs"].shape == (N, 4)
        assert arrays["action"].shape == (N, 1) and arrays["action"].dtype == np.float32
        expected = np.where(data.terminated, 0.0, 0.99)  # truncation (expert) bootstraps
        np.testing.assert_array_equal(arrays["discount"], expected)
        np.testing.assert_array_equal(arrays["init_obs"], data.obs[data.starts])
        assert arrays["init_weight"].shape == (E,) and arrays["init_weight"].sum() == 1.0
    assert mt.load_dataset("e").truncated[-1] and mt.batch_arrays(data, 0.5)["discount"][-1] == 0.5
    with pytest.raises(InvalidInputError, match="needs a MujocoDataset"):
        mt.batch_arrays({"obs": 1}, 0.99)


def test_an_existing_dataset_is_never_overwritten():
    did = mt.make_dataset(IP, "random", 2, seed=0)
    before = mt.load_dataset(did)
    with pytest.raises(
        InvalidInputError, match=r"already exists.*never overwritten.*minari delete"
    ):
        mt.make_dataset(IP, "random", 5, seed=1)
    after = mt.load_dataset(did)
    np.testing.assert_array_equal(before.obs, after.obs)
    assert after.num_episodes == 2


def test_an_interrupted_write_leaves_no_dataset(monkeypatch):
    from minari.dataset._storages import hdf5_storage

    write = hdf5_storage.HDF5Storage.update_episodes

    def half_then_interrupt(self, episodes):
        write(self, list(episodes)[:1])
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:  # (a context: undo must keep the fixture's setenv)
        patch.setattr(hdf5_storage.HDF5Storage, "update_episodes", half_then_interrupt)
        with pytest.raises(KeyboardInterrupt):
            mt.make_dataset(IP, "random", 3, seed=0)
    root = mt.datasets_root()
    assert mt.list_datasets() == [] and minari.list_local_datasets() == {}
    assert not os.path.exists(os.path.join(root, "exactrl/invertedpendulum/random-v0"))
    assert [e for e in os.listdir(root) if e.startswith(".exactrl-tmp-")] == []
    assert mt.make_dataset(IP, "random", 3, seed=0) == "exactrl/invertedpendulum/random-v0"


def test_bad_input_is_one_line():
    cases = [
        (lambda: mt.make_env("mujoco:Pendulum-v1"), "unknown MuJoCo env.*valid: mujoco:Inv"),
        (lambda: mt.make_dataset(IP, "mediumm", 2), "did you mean 'medium'"),
        (lambda: mt.make_dataset("mujoco:Hopper-v5", "medium", 2), "InvertedPendulum-v5 only"),
        (lambda: mt.make_dataset(IP, "medium", 0), "episodes must be an integer >= 1"),
        (lambda: mt.make_dataset(IP, "medium", 2, name="a b"), "not a Minari id"),
        (lambda: mt.load_dataset("nothing-here"), "no dataset 'nothing-here' under"),
        (lambda: mt.behavior_policy("random", noise=0.1), "noise applies to expert and medium"),
        (lambda: mt.reference_returns("mujoco:HalfCheetah-v5"), "no reference returns for Half"),
    ]
    for call, match in cases:
        with pytest.raises(InvalidInputError, match=match) as error:
            call()
        assert "\n" not in str(error.value)


def test_the_other_tasks_build(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # mujoco writes MUJOCO_LOG.TXT (a deprecation note) to the cwd
    assert mt.make_env("mujoco:HalfCheetah-v5").observation_space.shape == (17,)
    assert mt.make_env("Hopper-v5").action_space.shape == (3,)


# ----------------------------------------------------------------------------------------- CLI
def _cli(tmp_path, *args):
    env = {**os.environ, "MINARI_DATASETS_PATH": str(tmp_path / "cli")}
    return subprocess.run(
        [sys.executable, "-m", "exactrl", "dataset", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )


def test_cli_make_and_list(tmp_path, monkeypatch):
    out = _cli(tmp_path, "make", IP, "--quality", "medium", "--episodes", "2", "--json")
    assert out.returncode == 0, out.stderr
    record = json.loads(out.stdout)
    assert {"id", "path", "env", "quality", "episodes", "transitions", "mean_return"} <= set(record)
    assert {"std_return", "seed", "normalized_score", "ref_min_score", "ref_max_score"} <= set(
        record
    )
    assert record["path"] == str(tmp_path / "cli" / record["id"])
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "cli"))
    stored = minari.load_dataset(record["id"])
    assert record["transitions"] == stored.total_steps and record["episodes"] == 2
    returns = [float(np.sum(e.rewards)) for e in stored.iterate_episodes()]
    assert record["mean_return"] == pytest.approx(np.mean(returns), abs=1e-12)
    listed = _cli(tmp_path, "list", "--json")
    assert listed.returncode == 0, listed.stderr
    rows = json.loads(listed.stdout)["datasets"]
    assert [row["id"] for row in rows] == [record["id"]]
    twice = _cli(tmp_path, "make", IP, "--quality", "medium", "--episodes", "1")
    assert twice.returncode == 2 and twice.stderr.count("\n") == 1
    assert "already exists" in twice.stderr and "Traceback" not in twice.stderr


def test_cli_bad_quality_exits_2_with_one_line(tmp_path):
    out = _cli(tmp_path, "make", IP, "--quality", "expertt", "--episodes", "2")
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "did you mean 'expert'" in out.stderr
    assert "Traceback" not in out.stderr and out.stdout == ""


def test_the_command_line_parser_stays_light():
    """Building and parsing ``exactrl dataset ...`` imports none of mujoco, minari, torch."""
    code = (
        "import sys, exactrl.cli as c; "
        "c._build_parser(['dataset']).parse_args(['dataset', 'list']); "
        "c._build_parser(['list']).parse_args(['list']); "
        "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = set(out.stdout.split())
    assert not loaded & {"mujoco", "minari", "h5py", "torch", "function_approx"}, loaded


def test_the_light_parser_names_the_same_extra():
    from exactrl import cli_dataset

    assert cli_dataset._EXTRA == mt.MUJOCO_EXTRA
