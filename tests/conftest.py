"""Fixtures shared across the suite."""

import pytest
import torch


@pytest.fixture
def one_thread():
    """Run a test on one intra-op thread: rollouts of tiny tensors only gain contention from
    more on a shared 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _agents(base, folder) -> dict:
    from lqrl.config import update_config
    from lqrl.train import train

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        agents = {"runs": folder}
        for kind in ("quantum", "mlp"):
            cfg = update_config(base, {"policy": {"kind": kind}})
            result = train(cfg, folder / kind, progress=False)
            agents[kind] = (result.policy, cfg)
        return agents
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def default_agents(tmp_path_factory) -> dict:
    """The embedded default's quantum agent and its MLP counterpart, trained once per session
    exactly as `lqrl train` trains them (seed 0): {"quantum": (policy, config), "mlp": ...};
    their run folders lie under `default_agents["runs"]`."""
    from lqrl.config import Config

    return _agents(Config(), tmp_path_factory.mktemp("default-agents"))


@pytest.fixture(scope="session")
def ideal_agents(tmp_path_factory) -> dict:
    """`default_agents` trained on the ideal plant (configs/ideal.json), whose certificate is
    the one on (z, v_r, v_e)."""
    from tests.helpers import IDEAL

    return _agents(IDEAL, tmp_path_factory.mktemp("ideal-agents"))
