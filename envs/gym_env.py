"""A gymnasium view of one jvf env for CPU users: numpy in, numpy out, one env, jitted reset/step underneath."""

from __future__ import annotations

import gymnasium
import jax
import numpy as np
from gymnasium import spaces

from envs import language, tasks
from envs.core import ACTION_HIGH, ACTION_LOW, STATE_DIM
from envs.registry import make


class JvfGymEnv(gymnasium.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str = "drawer", split: str = "train", render_mode: str | None = None,
                 image_size: int = 64):
        self._env = make(task, split=split)
        self.task = task
        self.render_mode = render_mode
        self.action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(STATE_DIM,), dtype=np.float32)
        self._state = None
        self._renderer = None
        self._image_size = image_size

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        seed = int(self.np_random.integers(2**31)) if seed is None else seed
        self._state = self._env.reset(jax.random.PRNGKey(seed))
        return np.asarray(self._state.obs), self._info()

    def _info(self):
        info = self._state.info
        sc = info["scene"]
        spec = np.asarray(info["spec"])
        task = tasks.TASK_NAMES[int(spec[0])]
        b_color = sc["bowl_color"][spec[2]] if task == "place" else sc["block_color"][spec[2]]
        text = language.render_text(task, int(sc["block_color"][spec[1]]), int(b_color))
        return {"instruction": text, "spec": spec, "success": bool(info["success"]),
                "diverged": bool(info["diverged"])}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, np.float32)
        self._state = self._env.step(self._state, action)
        info = self._info()
        terminated = info["success"] or info["diverged"]
        truncated = bool(self._state.done) and not terminated
        return np.asarray(self._state.obs), float(self._state.reward), terminated, truncated, info

    def render(self):
        from envs.render import RenderConfig, Renderer

        if self._renderer is None:
            self._renderer = Renderer(self._env, RenderConfig(self._image_size, self._image_size))
            self._render_fn = jax.jit(self._renderer.render)
        return np.asarray(self._render_fn(self._state))
