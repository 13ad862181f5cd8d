"""The jvf tabletop env in MuJoCo MJX, in the mujoco_playground / brax shape.

``reset(key) -> State`` and ``step(state, action) -> State`` act on ONE env; batch them with ``jax.vmap``.
``TabletopEnv`` subclasses ``brax.envs.base.Env`` so brax's wrappers and trainers accept it.

Control follows V-JEPA 2-AC's interface:
  - state s_t [7]: end-effector xyz (m), end-effector orientation as extrinsic xyz Euler angles (rad, relative to
    the top-down grasp frame, so the nominal pose is (0, 0, 0)), gripper opening in [0, 1] (1 = fully open);
  - action a_t [7]: delta xyz, delta Euler, delta gripper target; clipped to ``ACTION_LOW``/``ACTION_HIGH``.
  - an action maps to arm joint targets by differential IK (damped least squares on the MJX Jacobian of the ee
    site, with a null-space pull toward the home posture) inside ``step``. Control period 0.1 s, physics substeps
    in ``lax.scan``.
A non-finite action or simulator state sets ``info["diverged"]``; the step is then rolled back to the last finite
physics state, and the episode ends (``done``) as a failure. NaNs never propagate into the state.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from envs import geometry, scene, splits, tasks

ACTION_DIM = 7
STATE_DIM = 7
ACTION_HIGH = np.array([0.05, 0.05, 0.05, 0.2, 0.2, 0.2, 1.0], np.float32)
ACTION_LOW = -ACTION_HIGH
WORKSPACE_LOW = np.array([0.20, -0.40, 0.012], np.float32)
WORKSPACE_HIGH = np.array([0.75, 0.40, 0.45], np.float32)
CONTROL_DT = 0.1
EPISODE_STEPS = {"drawer": 60, "pick": 60, "place": 100, "stack": 100}
IK_DAMPING = 0.05
NULLSPACE_GAIN = 0.2


class EnvError(ValueError):
    """Bad input at the env's Python boundary."""


class _Core:
    """The model, its MJX copy and resolved ids, shared by every env with the same physics settings.

    Its jitted ``reset``/``step`` take the per-task/per-split settings as a pytree argument, so one compiled
    program serves every task and split.
    """

    def __init__(self, timestep: float, arm_noise: float):
        self.timestep = timestep
        self.n_substeps = int(round(CONTROL_DT / timestep))
        if abs(self.n_substeps * timestep - CONTROL_DT) > 1e-9:
            raise EnvError(f"timestep {timestep} does not divide the control period {CONTROL_DT}")
        self.arm_noise = arm_noise
        self.mj_model = m = scene.build_model(timestep)
        self.mx = mjx.put_model(m)
        # Ids resolved from names once.
        self.arm_q = np.array([m.joint(f"robot:panda0_joint{i}").qposadr[0] for i in range(1, 8)])
        self.arm_v = np.array([m.joint(f"robot:panda0_joint{i}").dofadr[0] for i in range(1, 8)])
        self.finger_q = np.array([m.joint(f"robot:panda0_finger_joint{i}").qposadr[0] for i in (1, 2)])
        self.block_q = np.array([m.joint(f"block{i}").qposadr[0] for i in range(scene.NUM_BLOCKS)])
        self.block_v = np.array([m.joint(f"block{i}").dofadr[0] for i in range(scene.NUM_BLOCKS)])
        self.drawer_q = int(m.joint("drawer").qposadr[0])
        self.ee_site = int(m.site("ee").id)
        self.ee_body = int(m.site_bodyid[self.ee_site])
        self.pads = np.array([m.geom("pad_left").id, m.geom("pad_right").id])
        self.bowl_mocap = np.array([m.body_mocapid[m.body(f"bowl{i}").id] for i in range(scene.NUM_BOWLS)])
        self.home = np.asarray(scene.HOME_QPOS, np.float32)
        self.reset = jax.jit(self._reset)
        self.step = jax.jit(self._step)

    # ---- scene sampling ---------------------------------------------------------------------------------------
    @staticmethod
    def _random_subset(key, pool, n_valid, k):
        """k distinct entries of pool[:n_valid] in random order (pool [P] int32, n_valid traced)."""
        u = jax.random.uniform(key, pool.shape)
        u = jnp.where(jnp.arange(pool.shape[0]) < n_valid, u, 2.0)
        return pool[jnp.argsort(u)[:k]]

    def _sample_scene(self, p, key):
        k_col, k_bcol, k_cells, k_jit, k_bowl, k_bjit, k_yaw, k_light, k_int, k_instr = jax.random.split(key, 10)
        block_color = self._random_subset(k_col, p["colors"], p["num_colors"], scene.NUM_BLOCKS)
        bowl_color = self._random_subset(k_bcol, p["colors"], p["num_colors"], scene.NUM_BOWLS)
        side = p["side"]
        cells = jnp.array([[x, y] for x in (0.33, 0.41) for y in (0.22, 0.14, 0.06)], jnp.float32)  # [6, 2]
        cells = cells * jnp.stack([jnp.float32(1.0), side])  # mirror y for the held-out layout
        pick = jax.random.permutation(k_cells, 6)[:scene.NUM_BLOCKS]
        block_xy = cells[pick] + jax.random.uniform(k_jit, (scene.NUM_BLOCKS, 2), minval=-0.012, maxval=0.012)
        bowl_cells = jnp.array([[0.33, 0.11], [0.43, 0.21]], jnp.float32) * jnp.stack([jnp.float32(1.0), -side])
        bowl_xy = bowl_cells[jax.random.permutation(k_bowl, 2)] + jax.random.uniform(
            k_bjit, (scene.NUM_BOWLS, 2), minval=-0.01, maxval=0.01)
        yaw = jax.random.uniform(k_yaw, (scene.NUM_BLOCKS,), minval=-0.3, maxval=0.3)
        ldir = p["light_dir"] + p["light_jitter"] * jax.random.normal(k_light, (3,))
        ldir = ldir / jnp.linalg.norm(ldir)
        lo, hi = p["light_intensity"][0], p["light_intensity"][1]
        intensity = lo + (hi - lo) * jax.random.uniform(k_int, ())
        row = p["task_rows"][jax.random.randint(k_instr, (), 0, p["num_task_rows"])]
        spec = jnp.asarray(tasks.ALL_SPECS)[row]
        sc = {
            "block_color": block_color, "bowl_color": bowl_color, "block_xy": block_xy, "block_yaw": yaw,
            "bowl_xy": bowl_xy, "light_dir": ldir, "light_intensity": intensity,
            "floor_rgb": p["floor_rgb"], "floor_checker": p["floor_checker"],
        }
        return sc, spec

    # ---- reset / step -----------------------------------------------------------------------------------------
    def _reset(self, p, rng, full: bool = True) -> State:
        """``full`` False: positions only (kinematics and cameras, no dynamics), for posing scenes without simulating
        them (``experiments.synth_scenes``); contacts, forces and accelerations are then left at zero."""
        k_scene, k_arm = jax.random.split(rng)
        sc, spec = self._sample_scene(p, k_scene)
        d = mjx.make_data(self.mx)
        qpos = d.qpos
        arm = jnp.asarray(self.home) + self.arm_noise * jax.random.uniform(k_arm, (7,), minval=-1.0, maxval=1.0)
        qpos = qpos.at[self.arm_q].set(arm)
        qpos = qpos.at[self.finger_q].set(scene.FINGER_OPEN)
        for i in range(scene.NUM_BLOCKS):
            a = self.block_q[i]
            half = 0.5 * sc["block_yaw"][i]
            quat = jnp.stack([jnp.cos(half), 0.0 * half, 0.0 * half, jnp.sin(half)])
            pos = jnp.stack([sc["block_xy"][i, 0], sc["block_xy"][i, 1], jnp.float32(scene.BLOCK_HALF)])
            qpos = qpos.at[a:a + 3].set(pos).at[a + 3:a + 7].set(quat)
        qpos = qpos.at[self.drawer_q].set(0.0)
        mocap = d.mocap_pos.at[self.bowl_mocap, :2].set(sc["bowl_xy"]).at[self.bowl_mocap, 2].set(0.0)
        ctrl = jnp.concatenate([arm, jnp.full((2,), scene.FINGER_OPEN, jnp.float32)])
        d = d.replace(qpos=qpos, mocap_pos=mocap, ctrl=ctrl)
        d = mjx.forward(self.mx, d) if full else mjx.camlight(self.mx, mjx.kinematics(self.mx, d))
        info = {
            "scene": sc, "spec": spec.astype(jnp.int32), "grip_target": jnp.ones((), jnp.float32),
            "step": jnp.zeros((), jnp.int32), "episode_steps": p["episode_steps"],
            "diverged": jnp.zeros((), jnp.bool_), "success": jnp.zeros((), jnp.bool_),
        }
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=d, obs=self.obs(d), reward=zero, done=zero, metrics={"success": zero},
                     info=info)

    def obs(self, d) -> jax.Array:
        """-> s_t [7]: ee xyz, ee extrinsic xyz euler, gripper opening in [0, 1]."""
        pos = d.site_xpos[self.ee_site]
        euler = geometry.mat_to_euler(d.site_xmat[self.ee_site])
        grip = (d.qpos[self.finger_q[0]] + d.qpos[self.finger_q[1]]) / (2 * scene.FINGER_OPEN)
        return jnp.concatenate([pos, euler, grip[None]]).astype(jnp.float32)

    def object_state(self, d) -> tasks.ObjectState:
        bpos = jnp.stack([d.qpos[a:a + 3] for a in self.block_q])
        bvel = jnp.stack([d.qvel[a:a + 3] for a in self.block_v])
        quat = jnp.stack([d.qpos[a + 3:a + 7] for a in self.block_q])  # [3, 4] (w, x, y, z)
        w, x, y, z = quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3]
        yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        grip = (d.qpos[self.finger_q[0]] + d.qpos[self.finger_q[1]]) / (2 * scene.FINGER_OPEN)
        return tasks.ObjectState(
            block_pos=bpos, block_vel=bvel, block_yaw=yaw, bowl_pos=d.mocap_pos[self.bowl_mocap], drawer=d.qpos[self.drawer_q],
            grip=grip, pad_mid=d.geom_xpos[self.pads].mean(0))

    def _ik(self, d, pos_target, rot_target):
        """Damped least squares: joint targets [7] that move the ee site toward (pos_target [3], rot_target [3,3])."""
        jacp, jacr = mjx.jac(self.mx, d, d.site_xpos[self.ee_site], self.ee_body)  # [nv, 3] each
        J = jnp.concatenate([jacp[self.arm_v].T, jacr[self.arm_v].T], axis=0)  # [6, 7]
        e_pos = pos_target - d.site_xpos[self.ee_site]
        e_rot = geometry.rotvec_from_mat(rot_target @ d.site_xmat[self.ee_site].T)
        err = jnp.concatenate([e_pos, e_rot])  # [6]
        JJt = J @ J.T + IK_DAMPING**2 * jnp.eye(6)
        J_pinv = J.T @ jnp.linalg.solve(JJt, jnp.eye(6))  # [7, 6]
        q = d.qpos[self.arm_q]
        null = (jnp.eye(7) - J_pinv @ J) @ (NULLSPACE_GAIN * (jnp.asarray(self.home) - q))
        return q + J_pinv @ err + null

    def _step(self, state: State, action: jax.Array) -> State:
        d0 = state.pipeline_state
        info = state.info
        bad_action = ~jnp.all(jnp.isfinite(action))
        a = jnp.where(bad_action, 0.0, jnp.clip(action, ACTION_LOW, ACTION_HIGH)).astype(jnp.float32)
        s = state.obs
        pos_t = jnp.clip(s[:3] + a[:3], WORKSPACE_LOW, WORKSPACE_HIGH)
        rot_t = geometry.euler_to_mat(s[3:6] + a[3:6])
        grip_t = jnp.clip(info["grip_target"] + a[6], 0.0, 1.0)
        q_t = self._ik(d0, pos_t, rot_t)
        ctrl = jnp.concatenate([q_t, jnp.full((2,), grip_t * scene.FINGER_OPEN)]).astype(d0.ctrl.dtype)
        d = d0.replace(ctrl=ctrl)

        def substep(d, _):
            return mjx.step(self.mx, d), None

        d, _ = jax.lax.scan(substep, d, None, length=self.n_substeps)
        finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        diverged = info["diverged"] | bad_action | ~finite
        # Roll back to the last finite physics state: a NaN never spreads into the state or the data.
        d = jax.tree_util.tree_map(lambda new, old: jnp.where(finite, new, old), d, d0)
        in_time = info["step"] < info["episode_steps"]
        ok = tasks.success(self.object_state(d), info["spec"]) & ~diverged & in_time
        step = info["step"] + 1
        done = ok | diverged | (step >= info["episode_steps"])
        new_info = dict(info, grip_target=grip_t.astype(jnp.float32), step=step, diverged=diverged,
                        success=info["success"] | ok)
        reward = ok.astype(jnp.float32)
        return state.replace(pipeline_state=d, obs=self.obs(d), reward=reward, done=done.astype(jnp.float32),
                             metrics={"success": reward}, info=new_info)


@functools.lru_cache(maxsize=None)
def _core(timestep: float, arm_noise: float) -> _Core:
    return _Core(timestep, arm_noise)


class TabletopEnv(Env):
    """One task family (drawer / pick / place / stack) on the shared tabletop scene, in one scene split."""

    def __init__(self, task: str = "drawer", split: str = "train", *, timestep: float = 0.005,
                 episode_steps: int | None = None, arm_noise: float = 0.03):
        if task not in tasks.TASK_IDS:
            raise EnvError(f"unknown task {task!r}; known tasks: {', '.join(tasks.TASK_NAMES)}")
        self.task = task
        self.split = splits.get_split(split)
        self.episode_steps = int(episode_steps or EPISODE_STEPS[task])
        self.core = _core(float(timestep), float(arm_noise))
        self.mj_model, self.mx = self.core.mj_model, self.core.mx
        self.timestep, self.n_substeps = self.core.timestep, self.core.n_substeps
        # Everything that differs between tasks and splits is DATA, so all envs share two compiled programs.
        sp = self.split
        rows = tasks.TASK_SPEC_ROWS[task]
        colors = np.full(len(splits.COLOR_NAMES), -1, np.int32)
        colors[:len(sp.colors)] = sp.colors
        self.params = {
            "task_rows": jnp.asarray(np.pad(rows, (0, 6 - len(rows)), mode="edge"), jnp.int32),
            "num_task_rows": jnp.int32(len(rows)),
            "colors": jnp.asarray(colors),
            "num_colors": jnp.int32(len(sp.colors)),
            "side": jnp.float32(-1.0 if sp.blocks_left else 1.0),
            "light_dir": jnp.asarray(sp.light_dir, jnp.float32),
            "light_jitter": jnp.float32(sp.light_jitter),
            "light_intensity": jnp.asarray(sp.light_intensity, jnp.float32),
            "floor_rgb": jnp.asarray(sp.floor_rgb, jnp.float32),
            "floor_checker": jnp.float32(sp.floor_checker),
            "episode_steps": jnp.int32(self.episode_steps),
        }

    # ---- brax Env interface -----------------------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return STATE_DIM

    @property
    def action_size(self) -> int:
        return ACTION_DIM

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return CONTROL_DT

    # ---- API --------------------------------------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        """rng: a PRNG key (raw uint32[2] or typed). Deterministic in rng. Sample scene, instruction, arm pose."""
        return self.core.reset(self.params, rng)

    def step(self, state: State, action: jax.Array) -> State:
        """action float [7] -> next State. Shape and dtype are checked at the Python boundary (also when traced)."""
        action = jnp.asarray(action)
        if action.shape != (ACTION_DIM,):
            raise EnvError(f"action must have shape ({ACTION_DIM},) for one env, got {tuple(action.shape)}; "
                           "use jax.vmap(env.step) for a batch")
        if not jnp.issubdtype(action.dtype, jnp.floating):
            raise EnvError(f"action must be a float array, got dtype {action.dtype}")
        return self.core.step(state, action.astype(jnp.float32))

    def obs(self, state: State) -> jax.Array:
        return state.obs

    def object_state(self, state: State) -> tasks.ObjectState:
        return self.core.object_state(state.pipeline_state)

    def success(self, state: State, spec: jax.Array) -> jax.Array:
        """spec int32 [3] -> bool []: success of ANY scene instruction in this state."""
        return tasks.success(self.object_state(state), spec)

    def success_all(self, state: State) -> jax.Array:
        """-> bool [16], in tasks.ALL_SPECS order."""
        return tasks.success_all(self.object_state(state))
