"""The presets in examples/: what each one sets reaches the environment and the agent."""


def test_strong_preset_observes_prey_neighbours_and_uses_its_loss():
    from rl.config import load_toml
    from rl.core import PursuitCore
    from rl.train import build_agent

    cfg = load_toml("strong")
    core = PursuitCore(grid_size=cfg.shape, n_predators=cfg.n_predators, prey_neighbours=cfg.prey_neighbours)
    agent = build_agent(cfg, core)
    assert cfg.prey_neighbours and agent.obs_dim == core.obs_dim > 2 + 3 + 2 * 2
    assert agent.loss_name == cfg.loss


def test_paper_preset_keeps_table_ii_and_the_papers_protocol():
    from rl.agents import default_lr
    from rl.config import load_toml

    cfg = load_toml("paper")
    assert (cfg.lr or default_lr(cfg.optimizer)) == 6.25e-5 and cfg.optimizer == "adam"
    assert (cfg.eps_start, cfg.eps_end, cfg.eps_steps, cfg.target_update) == (1.0, 0.01, 100, 1000)
    assert (cfg.gamma, cfg.batch_size, cfg.replay_size, cfg.replay) == (0.95, 64, 1_000_000, "per")
    assert (cfg.parallel_envs, cfg.n_step, cfg.double) == (1, 1, False)
    # what the paper leaves open (examples/paper.toml): its replay ratio and its test policy
    assert (cfg.gradient_steps, cfg.test_epsilon) == (4, 0.05)
    assert (cfg.epochs, cfg.episodes_per_epoch, cfg.train_episodes) == (10, 50, 10)
