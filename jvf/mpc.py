"""Closed-loop model-predictive control: observe, encode, plan a chunk, run its first actions, re-plan.

One jitted program ``Runner.step`` does a whole MPC iteration for E episodes at once (vmapped): render the camera
frame of every env, encode it with the frozen encoder, plan a chunk per episode (the planner vmaps over its K
candidates inside), and run the chunk's first ``execute`` actions in the simulator. Episodes that are done (success,
time-out or divergence) are frozen: their state no longer changes. The host loop only decides when to stop and
collects what ``record`` returns, so the number of compiled programs is fixed (reset, step) whatever the episode
count or length.

The agent sees only pixels, the proprioceptive state s_t and the instruction's MiniLM embedding c; success is judged
by the env's predicate for the episode's sampled instruction.

Planner "cem-image" is baseline B1, V-JEPA 2-AC's image-goal CEM: it minimises ||z_hat_H - z_g||_1 and reads no
language. Its goal image is made per episode from the episode's own reset state: the scripted expert of the episode's
instruction (``envs.experts``, nominal noise) runs until the instruction holds (or ``MPCConfig.goal_steps`` pass), and
the camera frame of that state, encoded by the frozen encoder, is z_g [N, D]. This is one more compiled program
(``Runner.goal``). The result records whether the expert reached the goal (``goal_reached``) and when.

Planner "cem-lang" is baseline B2, "Language -> Latent + CEM": the goal latent is predicted from the language instead,
z_g_hat = A(z_0, c) with ``jvf.align``'s aligner A (``<ckpt>/align``), the reset frame's latent z_0 and the
instruction's embedding c; then it plans as B1 does. That is one more small compiled program (``Runner.align_goal``).

Planner "bc" is baseline B3, language-conditioned behaviour cloning: ``jvf.policy``'s flow policy (``<ckpt>/policy``)
draws one chunk per step from (z_t, s_t, c) and it is run; the world model and the value only score it for the logs.

    agent = load_agent("checkpoints/drawer", planner="select", K=64)
    runner = Runner(envs.make("drawer"), agent, MPCConfig())
    result = runner.run(jax.random.key(0), episodes=8, language_split="heldout_paraphrase")
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jvf
from jvf import encoder as enc
from jvf import planners

Array = jax.Array
# cem-image: B1, CEM on the image-goal energy (no language); cem-lang: B2, the same CEM to a goal latent that
# jvf.align predicts from the instruction and the reset frame; bc: B3, the language-conditioned flow policy (jvf.policy)
PLANNERS = ("select", "guided", "cem", "cem-image", "cem-lang", "bc")
IMAGE_GOAL_PLANNERS = ("cem-image", "cem-lang")  # CEM on the energy mean |z_hat_H - z_g|
CEM_SCALES = ("vjepa2", "data")  # planner_config's cem_scale


class AgentError(ValueError):
    """The agent cannot be built as asked (unknown planner, missing checkpoints)."""


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    execute: int = 1  # actions of each planned chunk run before re-planning (V-JEPA 2-AC runs 1)
    image_size: int = 64
    camera: str | None = None  # None: the agent's camera (the one its encoder was trained on)
    goal_steps: int | None = None  # cem-image: expert steps allowed to reach the goal image (None: the env's length)

    def __post_init__(self):
        if self.execute < 1:
            raise ValueError(f"execute must be >= 1, got {self.execute}")
        if self.goal_steps is not None and self.goal_steps < 1:
            raise ValueError(f"goal_steps must be >= 1, got {self.goal_steps}")


@dataclasses.dataclass(frozen=True)
class Agent:
    """Frozen encoder + planner models + planner config: everything a closed loop needs besides the env."""

    encoder: enc.FrozenEncoder
    models: planners.Models
    planner_cfg: Any
    name: str
    camera: str = "front"  # the scene camera its training frames came from (envs.scene.CAMERAS)
    align: Any = None  # B2 (cem-lang): (params, jvf.align.AlignConfig), the language-to-latent aligner

    @property
    def H(self) -> int:
        return self.planner_cfg.H


# Guided defaults: alpha(tau) = GUIDE_ALPHA * tau (raw action units), no guidance at the noise end of the flow. On the
# CPU drawer closed loop (K=16, 5-episode runs) this ramp succeeded in 8/10 episodes; a constant 0.0005 in 0/5 and a
# constant 0.002 in 0/25 (experiments/results/guided_variants_drawer_cpu.md).
GUIDE_ALPHA = 0.0005
GUIDE_SCHEDULE = "linear"
# Guide with log sigmoid(V), the log-probability of success (GuidedConfig.guide_score), since session 39: on one H100,
# drawer, K=16, 4 seeds x 100 held-out-paraphrase episodes, the same scenes for both, it succeeded in 354/400 against
# 319/400 for guiding with the logit (Fisher p = 0.001; experiments/results/gpu_h100_2026-12-24_session39.md).
# Objectives other than "terminal" have no success logit and keep guide_score "logit".
GUIDE_SCORE = "log_prob"


def planner_config(planner: str, H: int, *, K: int = 64, iterations: int = 10, guidance: float = GUIDE_ALPHA,
                   objective: str = "terminal", candidate_batch: int | None = None,
                   guide_schedule: str = GUIDE_SCHEDULE,
                   guide_dims: str = "all", at_clean_estimate: bool = False, disagreement_penalty: float = 0.0,
                   guide_score: str | None = None, trust_radius: float | None = None,
                   cem_scale: str = "vjepa2", action_stats: tuple | None = None):
    """The default config of each planner at horizon H (CEM: V-JEPA 2-AC's scheme with the value objective).
    Guided only: candidate_batch (candidates guided at once, a memory bound), guide_schedule (jvf.flow.AlphaSchedule
    kind with scale ``guidance``), guide_dims, at_clean_estimate, guide_score (None: GUIDE_SCORE with the terminal
    objective, "logit" with the others), trust_radius; see GuidedConfig. disagreement_penalty: select, guided
    (both guidance and selection) and cem (every sample's score; not with cem-image / cem-lang). CEM only: cem_scale
    "vjepa2" (V-JEPA 2-AC's std and bounds) or "data" (``cem.data_scaled`` with action_stats = (mean [7], std [7])
    of the training actions)."""
    if planner == "select":
        return planners.SelectConfig(K=K, H=H, objective=objective, disagreement_penalty=disagreement_penalty)
    if planner == "guided":
        from jvf.flow import AlphaSchedule

        alpha = float(guidance) if guide_schedule == "constant" else AlphaSchedule(guide_schedule, float(guidance))
        if guide_score is None:
            guide_score = GUIDE_SCORE if objective == "terminal" else "logit"
        return planners.GuidedConfig(K=K, H=H, alpha_schedule=alpha, objective=objective,
                                     candidate_batch=candidate_batch, guide_dims=guide_dims,
                                     at_clean_estimate=at_clean_estimate, disagreement_penalty=disagreement_penalty,
                                     guide_score=guide_score, trust_radius=trust_radius)
    if planner == "bc":
        return planners.BCConfig(H=H, objective=objective)
    if planner in ("cem",) + IMAGE_GOAL_PLANNERS:
        objective = "image" if planner in IMAGE_GOAL_PLANNERS else objective
        cfg = planners.CEMConfig(K=K, H=H, iterations=iterations, elites=max(1, K // 8), objective=objective,
                                 disagreement_penalty=disagreement_penalty)
        if cem_scale == "vjepa2":
            return cfg
        if cem_scale != "data":
            raise AgentError(f"unknown cem_scale {cem_scale!r}; choose one of {', '.join(CEM_SCALES)}")
        if action_stats is None:
            raise AgentError("cem_scale 'data' needs action_stats (mean, std) of the training actions")
        return planners.cem.data_scaled(cfg, *action_stats)
    raise AgentError(f"unknown planner {planner!r}; choose one of {', '.join(PLANNERS)}")


def load_agent(ckpt_dir: str | Path, planner: str = "select", *, K: int = 64, flow_steps: int = 10,
               objective: str = "terminal", **kw) -> Agent:
    """Build an Agent from a ``jvf.pipeline`` checkpoint directory (encoder, world_model, prior, value)."""
    from jvf import pipeline

    if planner not in PLANNERS:
        raise AgentError(f"unknown planner {planner!r}; choose one of {', '.join(PLANNERS)}")
    enc_params, ecfg = pipeline.load_stage(ckpt_dir, "encoder")
    wm_params, wcfg = pipeline.load_stage(ckpt_dir, "world_model")
    v_params, vcfg = pipeline.load_stage(ckpt_dir, "value")
    f_params, fcfg = pipeline.load_stage(ckpt_dir, "prior")
    pol = {}
    if planner == "bc":
        from jvf import policy as policy_mod

        pol_params, pol_cfg = policy_mod.load(ckpt_dir)
        if pol_cfg.H != fcfg.H:
            raise AgentError(f"the policy plans chunks of {pol_cfg.H} actions, the checkpoint's prior {fcfg.H}")
        pol = {"policy_params": pol_params, "policy_cfg": pol_cfg}
    models = planners.from_jvf(wm_params, wcfg, v_params, vcfg, f_params, fcfg, flow_steps=flow_steps, **pol)
    if kw.get("cem_scale") == "data":  # the dataset's action statistics, as the prior's normaliser holds them
        kw["action_stats"] = tuple(np.asarray(f_params["norm"][k], np.float64) for k in ("mean", "std"))
    cfg = planner_config(planner, fcfg.H, K=K, objective=objective, **kw)
    align = None
    if planner == "cem-lang":
        from jvf import align as align_mod

        align = align_mod.load(ckpt_dir)
        N, D = wcfg.grid[0] * wcfg.grid[1], wcfg.embed_dim
        if (align[1].num_tokens, align[1].embed_dim) != (N, D):
            raise AgentError(f"the aligner in {str(Path(ckpt_dir) / align_mod.STAGE)!r} maps [{align[1].num_tokens}, "
                             f"{align[1].embed_dim}] latents, the checkpoint's encoder gives [{N}, {D}]: retrain it")
    return Agent(enc.frozen(enc_params, ecfg), models, cfg, planner, camera=checkpoint_camera(ckpt_dir), align=align)


def checkpoint_camera(ckpt_dir: str | Path) -> str:
    """The camera of the dataset a ``jvf.pipeline`` checkpoint was trained on (``pipeline.trained_camera`` of its
    manifest). A checkpoint whose manifest is missing or holds no data_config does not say; that is an error."""
    from jvf import pipeline

    path = Path(ckpt_dir) / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise AgentError(f"{str(path)!r} is missing: the checkpoint does not say which camera it was trained "
                         f"on") from None
    except (OSError, ValueError) as e:
        raise AgentError(f"{str(path)!r} is unreadable: {e}") from None
    try:
        cam = pipeline.trained_camera(manifest, repr(str(path)))
    except pipeline.PipelineError as e:
        raise AgentError(str(e)) from None
    if cam is None:
        raise AgentError(f"{str(path)!r} has no data_config object: the checkpoint does not say which camera it "
                         f"was trained on")
    return cam


def instruction_text(spec, block_colors, bowl_colors, phrasing: int, split: str) -> str:
    """The text of scene instruction ``spec`` [3] with this episode's colours, in language split ``split``."""
    from envs import language
    from envs.tasks import TASK_NAMES

    task = TASK_NAMES[int(spec[0])]
    a_col = int(block_colors[int(spec[1])])
    b_col = int(bowl_colors[int(spec[2])] if task == "place" else block_colors[int(spec[2])])
    return language.render_text(task, a_col, b_col, phrasing=phrasing, split=split)


class Runner:
    """Batched closed loop of one env family with one agent. Compiles ``reset`` and ``step`` once each."""

    def __init__(self, env, agent: Agent, cfg: MPCConfig = MPCConfig()):
        from envs.render import RenderConfig, Renderer

        self.env, self.agent, self.cfg = env, agent, cfg
        if cfg.camera is not None and cfg.camera != agent.camera:
            raise AgentError(f"the runner renders camera {cfg.camera!r} but the agent's encoder was trained on "
                             f"camera {agent.camera!r}")
        self.camera = agent.camera
        self.renderer = Renderer(env, RenderConfig(cfg.image_size, cfg.image_size, agent.camera))
        if agent.encoder.cfg.image_size != cfg.image_size:
            raise AgentError(f"the encoder takes {agent.encoder.cfg.image_size}px frames, the runner renders "
                             f"{cfg.image_size}px")
        self.plan_fn = planners.make_planner(agent.planner_cfg)
        self._reset = jax.jit(jax.vmap(env.reset))
        self._step = jax.jit(self._step_impl)
        self._goal = jax.jit(self._goal_impl)
        self._align_goal = jax.jit(self._align_goal_impl)
        self.image_goal = getattr(agent.planner_cfg, "objective", None) == "image"
        self.lang_goal = agent.align is not None  # B2: the goal latent comes from the language
        if self.lang_goal and not self.image_goal:
            raise AgentError("an aligner (B2) goes with the image-goal objective (planner cem-lang)")

    def _goal_impl(self, encoder, states, key, goal_steps):
        """B1's goal images. states: E reset states; goal_steps [] int32 (traced, so that one program serves every
        length); -> (z_g [E, N, D], frames [E, h, w, 3] u8, reached [E] bool, steps [E] int32). The scripted expert
        runs from each state; an episode freezes once its instruction holds (or it diverges), the loop stops when all
        are frozen or after goal_steps steps, and the frame of each last state is encoded."""
        from envs import experts

        E = states.obs.shape[0]
        # the goal run gets its own time limit, so that success can register up to step goal_steps
        states = states.replace(info=dict(states.info, episode_steps=jnp.full((E,), goal_steps, jnp.int32)))
        k_init, k_act = jax.random.split(key)
        pstates = jax.vmap(experts.expert_init)(jax.random.split(k_init, E))
        act = jax.vmap(lambda st, ps, k: experts.expert_act(self.env, st, ps, k))

        def frozen(st):  # [E]
            return st.info["success"] | st.info["diverged"]

        def cond(carry):
            i, st, _ = carry
            return (i < goal_steps) & ~jnp.all(frozen(st))

        def body(carry):
            i, st, ps = carry
            a, ps_new = act(st, ps, jax.random.split(jax.random.fold_in(k_act, i), E))  # a [E, 7]
            new = jax.vmap(self.env.step)(st, a)
            f = frozen(st)

            def keep(n, o):
                return jnp.where(f.reshape((-1,) + (1,) * (n.ndim - 1)), o, n)

            return i + 1, jax.tree_util.tree_map(keep, new, st), jax.tree_util.tree_map(keep, ps_new, ps)

        _, states, _ = jax.lax.while_loop(cond, body, (jnp.int32(0), states, pstates))
        frames = jax.vmap(self.renderer.render)(states)  # [E, h, w, 3] u8
        reached = states.info["success"] & ~states.info["diverged"]
        return encoder.encode_batch(frames), frames, reached, states.info["step"]

    def _align_goal_impl(self, encoder, align_params, states, c):
        """B2's goal latents: E reset states, c [E, 384] -> z_g_hat [E, N, D] = A(E(frame_0), c)."""
        from jvf import align

        acfg = self.agent.align[1]
        z0 = encoder.encode_batch(jax.vmap(self.renderer.render)(states))  # [E, N, D]
        return jax.vmap(lambda z, cc: align.apply(align_params, acfg, z, cc))(z0, c)

    def align_goal(self, states, c) -> dict:
        """B2's goal latents for E reset states and instruction embeddings c [E, 384] -> {"z": [E, N, D]}."""
        z = self._align_goal(self.agent.encoder, self.agent.align[0], states, jnp.asarray(c, jnp.float32))
        return {"z": np.asarray(jax.device_get(z)), "source": "language"}

    def goal(self, states, key: Array) -> dict:
        """B1's goal images for E reset states (see _goal_impl) -> {"z": [E, N, D], "frames", "reached", "steps"}."""
        G = int(self.cfg.goal_steps or self.env.episode_steps)
        z, frames, reached, steps = self._goal(self.agent.encoder, states, key, jnp.int32(G))
        z, frames, reached, steps = jax.device_get((z, frames, reached, steps))
        return {"z": np.asarray(z), "frames": np.asarray(frames), "reached": np.asarray(reached),
                "steps": np.asarray(steps)}

    def _step_impl(self, encoder, models, states, pstates, c, key):
        """One MPC iteration for E episodes. c: the goals, [E, 384] instruction embeddings or (cem-image) [E, N, D]
        goal latents; -> (states, pstates, record)."""
        E = c.shape[0]
        frames = jax.vmap(self.renderer.render)(states)  # [E, h, w, 3] u8
        z = encoder.encode_batch(frames)  # [E, N, D]
        s = states.obs  # [E, 7]
        keys = jax.random.split(key, E)
        chunk, pstates, info = jax.vmap(
            lambda ps, zz, ss, cc, kk: self.plan_fn(models, ps, {"z": zz, "s": ss}, cc, kk))(pstates, z, s, c, keys)
        chunk = jnp.where(jnp.isfinite(chunk), chunk, 0.0)  # [E, H, 7]; the planners already fall back to hold
        done0 = states.done > 0.5  # [E]

        def run_action(st, a):  # a [E, 7]
            new = jax.vmap(self.env.step)(st, a)
            frozen = st.done > 0.5
            out = (st.obs, frozen)  # the state each action starts from, and whether the episode had ended
            st = jax.tree_util.tree_map(
                lambda n, o: jnp.where(frozen.reshape((-1,) + (1,) * (n.ndim - 1)), o, n), new, st)
            return st, out

        states, (s_exec, frozen_exec) = jax.lax.scan(run_action, states,
                                                     jnp.swapaxes(chunk[:, :self.cfg.execute], 0, 1))
        record = {"frames": frames, "s": s, "s_exec": jnp.swapaxes(s_exec, 0, 1),  # [E, execute, 7]
                  "ended_exec": jnp.swapaxes(frozen_exec, 0, 1),  # [E, execute]
                  "chunk": chunk, "done_before": done0, "scores": info["scores"],
                  "chosen": info["chosen"], "chosen_score": info["chosen_score"],
                  "predicted_values": info["predicted_values"],
                  "fallback": info["fallback"], "success": states.info["success"], "done": states.done > 0.5,
                  "diverged": states.info["diverged"], "success_all": jax.vmap(self.env.success_all)(states)}
        return states, pstates, record

    def reset(self, key: Array, episodes: int):
        return self._reset(self.episode_keys(key, episodes))

    @staticmethod
    def episode_keys(key: Array, episodes: int) -> Array:
        """The reset key of each episode: jax.random.split(key, E) (typed keys)."""
        return jax.random.split(key, episodes)

    @staticmethod
    def sample_texts(info: dict, key: Array, language_split: str) -> list[str]:
        """The instruction text of each episode: its spec and colours (host ``states.info``), a phrasing of
        ``language_split`` drawn with ``key`` (``run`` passes the second of its three keys)."""
        from envs import language as env_lang
        from envs.tasks import TASK_NAMES

        specs = np.asarray(info["spec"])
        bcol, wcol = np.asarray(info["scene"]["block_color"]), np.asarray(info["scene"]["bowl_color"])
        rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).astype(np.uint32).tolist())
        return [instruction_text(specs[e], bcol[e], wcol[e],
                                 env_lang.sample_phrasing(rng, TASK_NAMES[int(specs[e][0])], language_split),
                                 language_split) for e in range(len(specs))]

    def run(self, key: Array, episodes: int, *, language_split: str = "heldout_paraphrase", texts=None,
            text_embed=None, max_replans: int | None = None, on_step=None, specs=None) -> dict:
        """Run ``episodes`` episodes to the end. -> dict with per-episode success and per-iteration records.

        texts: optional list of instruction texts (one per episode) replacing the rendered ones (the env's sampled
        spec still decides success, unless ``specs`` [E, 3] replaces it). text_embed: texts -> [E, 384] (default:
        MiniLM). on_step(i, record_np, dt_s) is called after each MPC iteration with the host copy of its record.
        With an image-goal planner (cem-image) the goal is the expert's goal image of each episode, not the text
        (which is still rendered and logged); the result then has "goal" (``Runner.goal``'s dict). With cem-lang (B2)
        the goal is the aligner's latent from the text and the reset frame ("goal" is ``Runner.align_goal``'s dict).
        """
        from jvf import language

        k_reset, k_text, k_plan = jax.random.split(key, 3)
        states = self.reset(k_reset, episodes)
        if specs is not None:
            specs = np.asarray(specs, np.int32).reshape(episodes, 3)
            states = states.replace(info=dict(states.info, spec=jnp.asarray(specs)))
        info = jax.device_get(states.info)
        specs = np.asarray(info["spec"])
        bcol, wcol = np.asarray(info["scene"]["block_color"]), np.asarray(info["scene"]["bowl_color"])
        if texts is None:
            texts = self.sample_texts(info, k_text, language_split)
        texts = [language.validate_instruction(t) for t in texts]
        if len(texts) != episodes:
            raise AgentError(f"{len(texts)} instruction texts for {episodes} episodes")
        goal = None
        if self.lang_goal:  # B2: the goal latent predicted from the instruction and the reset frame
            print(f"[jvf] aligning the instruction(s) to goal latents (B2; compiles one more small program the first "
                  f"time)", flush=True)
            goal = self.align_goal(states, (text_embed or language.embed)(texts))
            c = jnp.asarray(goal["z"], jnp.float32)  # [E, N, D]
        elif self.image_goal:  # B1: the goal latent of each episode, from its own reset state; the key is kept apart
            print(f"[jvf] making the goal images: the scripted expert from each of the {episodes} reset state(s) "
                  f"(compiles one more program the first time)", flush=True)
            goal = self.goal(states, jax.random.fold_in(key, 7))
            c = jnp.asarray(goal["z"], jnp.float32)  # [E, N, D]
        else:
            c = jnp.asarray((text_embed or language.embed)(texts), jnp.float32)  # [E, 384]
        pstates = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (episodes,) + x.shape),
                                         planners.init_state(self.agent.planner_cfg))
        T = int(self.env.episode_steps)
        n_iter = -(-T // self.cfg.execute) if max_replans is None else int(max_replans)
        records, latencies = [], []
        for i in range(n_iter):
            t0 = time.perf_counter()
            states, pstates, rec = self._step(self.agent.encoder, self.agent.models, states, pstates, c,
                                              jax.random.fold_in(k_plan, i))
            rec = jax.device_get(jvf.await_ready(rec, f"re-plan {i} of {episodes} episode(s)",
                                                 hint="A batch of one episode does not hang: run one episode per "
                                                      "batch (experiments.closed_loop --batch 1)."))
            dt = time.perf_counter() - t0
            latencies.append(dt)
            records.append(rec)
            if on_step is not None:
                on_step(i, rec, dt)
            if bool(np.all(rec["done"])):
                break
        final = jax.device_get(states)
        return {"success": np.asarray(final.info["success"]), "diverged": np.asarray(final.info["diverged"]),
                "steps": np.asarray(final.info["step"]), "texts": texts, "specs": specs, "block_colors": bcol,
                "bowl_colors": wcol, "records": records, "iteration_seconds": latencies,
                "final_state_s": np.asarray(final.obs),
                "reset_keys": np.asarray(jax.random.key_data(self.episode_keys(k_reset, episodes))),  # [E, 2]
                "spec_override": specs is not None, "camera": self.camera,
                **({"goal": goal} if goal is not None else {})}


def episode_outcomes(result: dict) -> dict:
    """What each episode of ``Runner.run`` achieved, beyond its own instruction's success. -> counts over episodes.

    Reads every MPC iteration's ``success_all`` record (bool [E, 16], tasks.ALL_SPECS order, the state after the
    iteration's executed actions) and counts the episodes in which, at some iteration,
    - ``own``: the episode's own instruction held (its reported success);
    - ``same_task_other``: another instruction of the same task held, e.g. a pick episode that lifted another block;
    - ``same_task_other_only``: that, and the own instruction never held (the task was done on the wrong object);
    - ``same_task_any``: some instruction of the episode's task held, own or not (for pick: some block was lifted);
    - ``other_task``: an instruction of another task held (say, the drawer was opened during a pick episode).
    This separates "could not do the task at all" from "did it to the wrong object" when a closed loop fails.
    """
    from envs.tasks import ALL_SPECS, spec_rows

    specs = np.asarray(result["specs"], np.int64).reshape(-1, 3)  # [E, 3]
    E = specs.shape[0]
    recs = result["records"]
    if not recs:
        raise ValueError("episode_outcomes: the result holds no MPC iteration records")
    hit = np.any(np.stack([np.asarray(r["success_all"], bool) for r in recs]), axis=0)  # [E, 16], ever held
    if hit.shape != (E, len(ALL_SPECS)):
        raise ValueError(f"episode_outcomes: success_all records have shape {hit.shape}, expected "
                         f"({E}, {len(ALL_SPECS)})")
    own_row = spec_rows(specs)  # [E]
    if (own_row < 0).any():
        bad = int(np.nonzero(own_row < 0)[0][0])
        raise ValueError(f"episode_outcomes: episode {bad}'s spec {specs[bad].tolist()} is not a scene instruction")
    same_task = ALL_SPECS[None, :, 0] == specs[:, None, 0]  # [E, 16]
    is_own = np.arange(len(ALL_SPECS))[None, :] == own_row[:, None]  # [E, 16]
    own = hit[np.arange(E), own_row]
    other = np.any(hit & same_task & ~is_own, axis=1)
    return {"episodes": E, "own": int(own.sum()), "same_task_other": int(other.sum()),
            "same_task_other_only": int((other & ~own).sum()), "same_task_any": int((own | other).sum()),
            "other_task": int(np.any(hit & ~same_task, axis=1).sum())}


def write_episode_logs(result: dict, out_dir: str | Path, *, env_name: str, split: str, planner: str,
                       execute: int, image_size: int, force: bool = False, start_index: int = 0,
                       paths: list | None = None) -> list[Path]:
    """One MCAP file per episode (jvf.logs): frames, states, executed actions, plan info, success labels."""
    from envs.splits import COLOR_NAMES
    from envs.tasks import ALL_SPECS, TASK_NAMES
    from jvf import logs

    written = []
    recs = result["records"]
    E = len(result["texts"])
    for e in range(E):
        spec = result["specs"][e]
        task = TASK_NAMES[int(spec[0])]
        b_col = result["bowl_colors"][e][spec[2]] if task == "place" else result["block_colors"][e][spec[2]]
        path = Path(paths[e]) if paths is not None else logs.episode_path(out_dir, source="plan", env=env_name,
                                                                           split=split, index=start_index + e)
        info = {"env": env_name, "split": split, "reset_key": logs.key_to_list(result["reset_keys"][e]),
                "dt": logs.DEFAULT_DT, "spec_override": bool(result.get("spec_override", False)),
                "image_size": [image_size, image_size], "camera": result.get("camera", "front"), "source": "plan",
                "planner": planner, "execute": execute,
                "episode_index": start_index + e, "batch_episodes": E, "batch_index": e}
        goal = result.get("goal")
        if goal is not None and "reached" in goal:  # B1: whether the expert reached the instruction, and when
            info.update(goal_source="expert_image", goal_reached=bool(goal["reached"][e]),
                        goal_steps=int(goal["steps"][e]))
        elif goal is not None:  # B2: the goal latent was predicted from the language; there is no goal image
            info.update(goal_source="aligned_language")
        with logs.EpisodeLogWriter(path, info=info, force=force) as w:
            w.write_instruction({"task": task, "spec": [int(x) for x in spec],
                                 "a_color": COLOR_NAMES[int(result["block_colors"][e][spec[1]])],
                                 "b_color": COLOR_NAMES[int(b_col)]}, result["texts"][e])
            if goal is not None and "frames" in goal:
                w.write_goal_image(goal["frames"][e])
            t = 0
            for i, rec in enumerate(recs):
                if rec["done_before"][e]:
                    break
                scores = np.asarray(rec["scores"][e], np.float64)
                chosen = int(rec["chosen"][e])
                if chosen == len(scores):  # CEM: the returned chunk is the final mean, logged as candidate K
                    scores = np.append(scores, rec["chosen_score"][e])
                bad = ~np.isfinite(scores)
                # JSON holds no NaN/inf: non-finite candidate values are logged as -1e9 and counted.
                plan = {"planner": planner, "candidate_values": np.where(bad, -1e9, scores).tolist(),
                        "chosen": max(chosen, 0), "nonfinite_candidates": int(bad.sum()),
                        "predicted_values": np.nan_to_num(rec["predicted_values"][e], nan=-1e9, neginf=-1e9,
                                                          posinf=1e9).tolist(),
                        "latency_ms": 1e3 * result["iteration_seconds"][i], "fallback": bool(rec["fallback"][e])}
                warn = None
                if bool(rec["fallback"][e]):
                    warn = {"message": "every candidate scored non-finite; executing the hold chunk (no motion, "
                                       "gripper unchanged)", "code": "planner_fallback"}
                for j in range(execute):
                    if rec["ended_exec"][e, j]:
                        break
                    w.write_step(t, state=rec["s_exec"][e, j], action=rec["chunk"][e, j],
                                 image=rec["frames"][e] if j == 0 else None, plan=plan if j == 0 else None,
                                 warning=warn if j == 0 else None)
                    t += 1
            labels = [{"text": instruction_text(ALL_SPECS[j], result["block_colors"][e], result["bowl_colors"][e],
                                                phrasing=0, split="train"),
                       "success": bool(recs[-1]["success_all"][e, j]),
                       "spec": {"task": TASK_NAMES[int(ALL_SPECS[j][0])], "a": int(ALL_SPECS[j][1]),
                                "b": int(ALL_SPECS[j][2])}} for j in range(len(ALL_SPECS))]
            w.write_step(t, state=result["final_state_s"][e], success={
                "success": bool(result["success"][e]), "labels": labels}, diverged=bool(result["diverged"][e]))
        written.append(path)
    return written
