"""End to end with the real envs: an episode stepped in MJX, logged to MCAP (with rendered frames), replayed and
re-simulated from its logged reset key."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jvf import logs, replay


def test_logged_episode_resimulates(reset_step, tmp_path, capsys):
    env, _, _ = reset_step
    from envs.render import RenderConfig, Renderer

    render = jax.jit(Renderer(env, RenderConfig(32, 32)).render)
    key = jax.random.PRNGKey(5)
    s = env.reset(key)
    rng = np.random.default_rng(0)
    path = tmp_path / "ep.mcap"
    info = {"env": "drawer", "split": "train", "reset_key": logs.key_to_list(key), "source": "test",
            "image_size": [32, 32]}
    with logs.EpisodeLogWriter(path, info=info) as w:
        w.write_instruction({"task": "drawer", "a": 0, "b": 0}, "open the drawer")
        for t in range(6):
            a = (rng.uniform(-1, 1, 7) * np.asarray(env_bounds())).astype(np.float32)
            w.write_step(t, state=np.asarray(s.obs), action=a, image=np.asarray(render(s)),
                         success=bool(s.info["success"]))
            s = env.step(s, jnp.asarray(a))
        w.write_step(6, state=np.asarray(s.obs), image=np.asarray(render(s)), success=bool(s.info["success"]))
    log = logs.read_log(path)
    assert log.complete and len(log.images()) == 7
    res = replay.resim(log)
    assert res.steps_compared == 7
    assert res.max_deviation < 1e-4, res.per_dim
    assert replay.main([str(path), "--resim"]) == 0
    out = capsys.readouterr().out
    assert "drawer" in out and "open the drawer" in out


def env_bounds():
    import envs

    return envs.ACTION_HIGH * 0.5
