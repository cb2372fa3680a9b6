"""Shared fixtures: one cached simulator env per (task, control mode, kwargs) per session."""
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # so `pytest` works as well as `python -m pytest`
    sys.path.insert(0, str(ROOT))


@pytest.fixture
def small_world(tmp_path_factory, monkeypatch):
    """A private skill and roadmap cache for the session (CBL_CACHE) and skills fitted from
    6 demonstrations, so a test that trains or refines takes seconds. A module takes it
    with `pytestmark = [..., pytest.mark.usefixtures("small_world")]`."""
    monkeypatch.setenv("CBL_CACHE", str(tmp_path_factory.getbasetemp() / "cbl-cache"))
    monkeypatch.setattr("actors.skills.DEMOS", 6)


@pytest.fixture(scope="session")
def make_cbl_env():
    """Factory: make_cbl_env(task_id, control_mode="pd_joint_pos", **kwargs) -> env.

    Envs are cached for the session (creation costs ~1 s) and built on the CPU backend
    with obs_mode="state_dict"; tests must reset them before use.
    """
    import gymnasium as gym

    import actors  # noqa: F401  (registers the CBL tasks)

    cache = {}

    def make(task_id, control_mode="pd_joint_pos", **kwargs):
        key = (task_id, control_mode, tuple(sorted(kwargs.items())))
        if key not in cache:
            kwargs.setdefault("obs_mode", "state_dict")
            cache[key] = gym.make(task_id, sim_backend="physx_cpu", control_mode=control_mode,
                                  **kwargs)
        return cache[key]

    yield make
    for env in cache.values():
        env.close()


def pytest_collection_modifyitems(config, items):
    """The `chaos`, `experiment`, `robot` and `long` cases are slow too: `-m "not slow"` (make
    test-fast) leaves them out without naming them. So is every test of tests/ursim/: each
    starts a `cbl ursim` process and connects the genuine ur-rtde client, whose disconnect
    and destructor sleep 2 s in all (measured), so the emulator's protocol runs in make
    test, not in the quick loop."""
    ursim = Path(__file__).parent / "ursim"
    for item in items:
        if (any(item.get_closest_marker(m) for m in ("chaos", "experiment", "robot", "long"))
                or ursim in Path(str(item.fspath)).parents):
            item.add_marker(pytest.mark.slow)
