"""The Gymnasium shield and the System env, on real gymnasium loops."""

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from ddscbf_gp import ConfigError, Shield, load_system  # noqa: E402
from ddscbf_gp.gym import SafetyShield, SystemEnv  # noqa: E402


@pytest.fixture(scope="module")
def pendulum():
    return load_system("pendulum")


def _episodes(env, policy, episodes, seed=0):
    safe, infos = 0, []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        while True:
            obs, _, term, trunc, info = env.step(policy(obs))
            infos.append(info)
            if term or trunc:
                safe += info["safe"]
                break
    return safe, infos


@pytest.mark.filterwarnings("ignore:.*we recommend using a symmetric and normalized space:UserWarning")
def test_system_env_passes_the_gymnasium_checker(pendulum):
    """Every other checker warning is an error (pyproject's filterwarnings); U is the system's own box."""
    env = SystemEnv(pendulum, horizon=0.5)
    check_env(env, skip_render_check=True)


def test_system_env_is_seeded_and_holds_no_diffusion(pendulum):
    env = SystemEnv(pendulum, horizon=0.3)
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=5)
        traj = [obs]
        for _ in range(30):
            obs, *_ = env.step(np.array([0.0]))
            traj.append(obs)
        runs.append(np.array(traj))
    assert np.array_equal(runs[0], runs[1])
    obs_other, _ = env.reset(seed=6)
    assert not np.array_equal(obs_other, runs[0][0])
    assert not any(hasattr(env, a) for a in ("oracle", "b", "_oracle"))  # only the sampler, which hides b
    with pytest.raises(ConfigError, match="call reset"):
        SystemEnv(pendulum).step(np.zeros(1))


def test_env_terminates_when_leaving_C(pendulum):
    env = SystemEnv(pendulum, horizon=5.0)
    env.reset(seed=0, options={"x0": [0.2, 0.1]})
    for _ in range(500):
        _, r, term, trunc, info = env.step(np.array([5.0]))  # push one way: leaves C
        if term or trunc:
            break
    assert term and not trunc and info["safe"] is False and (info["h"] <= 0 or r < -1)


def test_shield_wrapper_replaces_actions_and_reports(pendulum):
    shield = Shield(pendulum)
    env = SafetyShield(SystemEnv(pendulum, horizon=1.0), shield)
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = rng.uniform(-5, 5, size=1)
        expected = shield.filter(obs, a)
        obs_before = obs
        obs, _, term, trunc, info = env.step(a)
        s = info["shield"]
        assert set(s) == {
            "status",
            "fallback",
            "h",
            "margin",
            "delta",
            "constraint",
            "u_nom",
            "u",
            "modified",
        }
        assert np.array_equal(s["u"], expected.u) and s["status"] == expected.status
        assert s["h"] == pytest.approx(
            float(pendulum.barrier.value(__import__("torch").tensor(obs_before)[None])[0])
        )
        assert s["modified"] == (abs(float(s["u"][0]) - float(a[0])) > 1e-12)
        if term or trunc:
            break


def test_shield_raises_the_safe_rate_in_a_gym_loop(pendulum):
    """Random actions leave C; the same seeded episodes behind the CBF shield stay in it."""
    n_ep = 8
    plain = SystemEnv(pendulum, horizon=2.0)
    plain.action_space.seed(0)
    safe_plain, _ = _episodes(plain, lambda o: plain.action_space.sample(), n_ep)
    shielded = SafetyShield(SystemEnv(pendulum, horizon=2.0), Shield(pendulum))
    shielded.action_space.seed(0)
    safe_shield, infos = _episodes(shielded, lambda o: shielded.action_space.sample(), n_ep)
    assert safe_plain <= 2 and safe_shield == n_ep
    assert any(i["shield"]["modified"] for i in infos) and not all(i["shield"]["modified"] for i in infos)


def test_state_fn_and_nominal_mapping(pendulum):
    """A normalised action in [-1, 1] mapped to U by ``nominal``; the state taken from the unwrapped env."""
    base = SystemEnv(pendulum, horizon=0.2)
    env = SafetyShield(
        base, Shield(pendulum), state_fn=lambda obs: base._x[0].numpy(), nominal=lambda a, x: 5.0 * a
    )
    env.reset(seed=2)
    _, _, _, _, info = env.step(np.array([0.1]))
    assert info["shield"]["u_nom"][0] == pytest.approx(0.5)
    with pytest.raises(ConfigError, match="shield: got"):
        SafetyShield(base, "not a shield")
