"""Does sample-then-select's score order the K candidates the way the simulator does? (issue 7, item 2: what limits
the closed loop.)

    python -m experiments.candidate_fidelity --ckpt checkpoints/pick --env pick --scenes 4 --starts 0,7,14 --K 16 \
        --text-table .jvf_text/minilm_table.npz --out experiments/results/candidate_fidelity_pick_cpu.json

Start states come from the nominal scripted expert (``envs.experts``): each of ``--scenes`` scenes is reset and the
expert runs ``t0`` control steps, for each ``t0`` in ``--starts`` (for pick at 5 ms physics: phase 0 approach from
step 0, 1 descend from about 7, 2 close the fingers from about 14, success from about 21). The instruction is the
scene's own, phrased with a held-out paraphrase. At each start state, exactly as ``jvf.planners.select`` does at
K = ``--K``:

    frame -> z (frozen encoder); u_k ~ flow prior (k < K); z_hat_k = rollout(z, s, u_k); score_k = V(z_hat_k,H, c)

plus one more candidate, the expert's own next H actions (index K; it is never among select's choices). Then every
candidate is run for real in MJX from the same state (H control steps, open loop, as if all H were executed), its last
frame rendered and encoded, and scored by the same value: ``score_true_k = V(E(x_H), c)``. Per candidate the
simulator also gives: the own instruction's success at any of the H steps, another block's pick success (same task,
other object), the distance from the named block to the finger-pad midpoint at step H, and whether the block is held.

Per start state it reports (then means over the states of each ``t0``):
  * rho(imagined, true score): does the world model preserve the value's ranking? (Spearman over the K prior samples)
  * rho(true score, -distance): does the value, on real futures, order candidates by progress to the named block?
  * rho(imagined score, -distance): both together, what select acts on;
  * the chosen candidate's (argmax imagined) distance and success, against the mean over the K (a random choice),
    the best of the K by distance (what the prior offers), and the argmax of the true score (select with a perfect
    world model);
  * the expert chunk's rank among the K + 1 by imagined and by true score (0 = top), its distance and success.

``--posed-twin`` adds a control for the value's reading of real frames: every real end state is re-posed as
``envs.synth.make_approach_generator`` poses its hands (same blocks, fingers and pad midpoint; the arm placed by the
IK with the scene's home hand orientation), rendered and scored, giving rho(twin score, progress) beside
rho(true score, progress) and the real hand's rotation away from home.

Compiles three programs (four with ``--posed-twin``: expert prefix, planning scores, chunk execution, twins); on the 2-core CPU allow about 30 min
for 12 states x 17 candidates. Writes the JSON and a markdown table beside it.
"""
from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

import envs
from envs import experts, tasks
from experiments.common import markdown_head, provenance, write_json_and_markdown
from jvf import mpc
from jvf.planners import common


def expert_prefix(env, steps: int):
    """-> jitted fn(keys [S]) -> (states stacked [steps + 1, S], expert actions [steps, S, 7]): the nominal expert
    from reset; row t of the states is the state after t actions."""
    cfg = experts.NOMINAL

    def episode(key):
        k0, k1, k2 = jax.random.split(key, 3)
        s0 = env.reset(k0)
        ps = experts.expert_init(k1, cfg)

        def body(c, k):
            s, ps = c
            a, ps = experts.expert_act(env, s, ps, k, cfg)
            return (env.step(s, a), ps), (s, a)

        (last, _), (states, acts) = jax.lax.scan(body, (s0, ps), jax.random.split(k2, steps))
        states = jax.tree_util.tree_map(lambda xs, x: jnp.concatenate([xs, x[None]]), states, last)
        return states, acts

    return jax.jit(jax.vmap(episode, out_axes=(1, 1)))


def make_scorer(runner: mpc.Runner, K: int, latents: bool = False):
    """-> jitted fn(encoder, models, states [B], c [B, 384], extra_u [B, H, 7], key) -> (u [B, K+1, H, 7],
    imagined scores [B, K+1]): select's K prior proposals and scores, plus the extra chunk's. With ``latents`` a
    third output, the imagined last latents z_hat_H [B, K+1, N, D]."""
    renderer = runner.renderer

    def one(encoder, models, state, c, extra_u, key):
        z = encoder.encode_batch(renderer.render(state)[None])[0]  # [N, D]
        s = state.obs  # [7]
        u = jax.vmap(lambda k: models.propose(models.params, k, z, s))(jax.random.split(key, K))  # [K, H, 7]
        u = jnp.concatenate([u, extra_u[None]])  # [K+1, H, 7]
        f = common.score_fn(models, "terminal", c)
        z_hat = common.rollout_all(models, z, s, u)  # [K+1, H, N, D]
        return (u, jax.vmap(f)(z_hat), z_hat[:, -1]) if latents else (u, jax.vmap(f)(z_hat))

    return jax.jit(jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0)))


def make_executor(env, runner: mpc.Runner, keep_last: bool = False, latents: bool = False):
    """-> jitted fn(encoder, models, states [B], u [B, C, H, 7], c [B, 384]) -> per candidate [B, C]: true score of
    the last frame, own success at any step, another same-task instruction's success at any step, distance from the
    named block to the pad midpoint at step H, held at step H. With ``keep_last`` it returns (that dict, the states
    after the H steps [B, C]) for ``make_twin_scorer``; with ``latents`` the dict also holds "z" [B, C, N, D], the
    encoded last frames, and "dist_all" [B, C, NUM_BLOCKS], every block's distance to the pad midpoint at step H."""
    renderer = runner.renderer

    def one(encoder, models, state, u, c):  # u [C, H, 7]
        spec = state.info["spec"]
        same_task = (jnp.asarray(tasks.ALL_SPECS)[:, 0] == spec[0]) & \
            ~jnp.all(jnp.asarray(tasks.ALL_SPECS) == spec[None], axis=1)  # [16]

        def run(chunk):
            def body(st, a):
                st = env.step(st, a)
                return st, (env.success(st, spec), jnp.any(env.success_all(st) & same_task))

            last, (own, other) = jax.lax.scan(body, state, chunk)
            obj = env.object_state(last)
            dist = jnp.linalg.norm(obj.block_pos[spec[1]] - obj.pad_mid)
            extra = (jnp.linalg.norm(obj.block_pos - obj.pad_mid[None], axis=-1),) if latents else ()  # [NUM_BLOCKS]
            return (last, own.any(), other.any(), dist, tasks.held(obj, spec[1])) + extra

        last, own, other, dist, held, *dist_all = jax.vmap(run)(u)
        z = encoder.encode_batch(jax.vmap(renderer.render)(last))  # [C, N, D]
        true = jax.vmap(lambda zz: models.terminal(models.params, zz, c))(z).astype(jnp.float32)
        res = {"score_true": true, "own_success": own, "other_success": other, "dist": dist, "held": held,
               **({"z": z, "dist_all": dist_all[0]} if latents else {})}
        return (res, last) if keep_last else res

    return jax.jit(jax.vmap(one, in_axes=(None, None, 0, 0, 0)))


def make_twin_scorer(env, runner: mpc.Runner):
    """The posed twin of each real end state, as ``envs.synth.make_approach_generator`` poses its hands: the same
    blocks, fingers and pad midpoint, but the arm placed kinematically by the env's IK with the scene's home hand
    orientation (its reset pose) and zero velocity. Scoring the twins separates what the approach scenes taught
    (progress at a fixed orientation) from what differs in the real frames (the hand's orientation and the arm's
    configuration after driving there).

    -> jitted fn(encoder, models, last [B, C] states, rot [B, 3, 3] home ee orientation, c [B, 384]) -> per candidate
    [B, C]: "score_twin" (V of the twin's frame), "twin_hand_err" (m, pad midpoint miss), "twin_rot_deg" (angle
    between the real and the home hand orientation)."""
    from mujoco import mjx

    from envs.synth import pose_arm

    renderer, core = runner.renderer, env.core

    def one(encoder, models, last, rot, c):
        def twin(st):
            d = st.pipeline_state
            target = core.object_state(d).pad_mid  # [3]
            dt = pose_arm(core, d, target, rot)
            dt = mjx.camlight(core.mx, dt.replace(qvel=jnp.zeros_like(dt.qvel)))
            err = jnp.linalg.norm(core.object_state(dt).pad_mid - target)
            cos = (jnp.trace(rot.T @ d.site_xmat[core.ee_site]) - 1.0) / 2.0
            return st.replace(pipeline_state=dt, obs=core.obs(dt)), err, jnp.degrees(jnp.arccos(jnp.clip(cos, -1, 1)))

        tw, err, ang = jax.vmap(twin)(last)
        z = encoder.encode_batch(jax.vmap(renderer.render)(tw))  # [C, N, D]
        score = jax.vmap(lambda zz: models.terminal(models.params, zz, c))(z).astype(jnp.float32)
        return {"score_twin": score, "twin_hand_err": err, "twin_rot_deg": ang}

    return jax.jit(jax.vmap(one, in_axes=(None, None, 0, 0, 0)))


def start_layout(starts: list[int], S: int, H: int, acts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The B = len(starts) * S start states, start-major: state b is scene ``b % S`` after ``starts[b // S]`` expert
    steps. acts [T, S, 7]: the expert's actions from reset (T >= max(starts) + H). -> (scene [B], start [B],
    expert_u [B, H, 7]: the expert's next H actions from each start state, its extra candidate)."""
    acts = np.asarray(acts)
    if acts.ndim != 3 or acts.shape[1] != S or acts.shape[0] < max(starts) + H:
        raise ValueError(f"expert actions of shape {acts.shape}; need [>= {max(starts) + H}, {S}, 7]")
    scene, start = np.tile(np.arange(S), len(starts)), np.repeat(np.asarray(starts, int), S)
    return scene, start, np.stack([acts[t:t + H, i] for i, t in zip(scene, start)])


def _rho(a, b) -> float | None:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    return float(stats.spearmanr(a, b).statistic)


def per_state(imag: np.ndarray, r: dict, K: int) -> dict:
    """imag [K+1]; r: the executor's arrays for one state, [K+1] each (index K = the expert chunk)."""
    true, dist = r["score_true"], r["dist"]
    own, other, held = r["own_success"], r["other_success"], r["held"]
    ch, orc, best = int(np.argmax(imag[:K])), int(np.argmax(true[:K])), int(np.argmin(dist[:K]))
    return {
        "rho_imagined_true": _rho(imag[:K], true[:K]), "rho_true_progress": _rho(true[:K], -dist[:K]),
        "rho_imagined_progress": _rho(imag[:K], -dist[:K]),
        "chosen": {"dist": float(dist[ch]), "own_success": bool(own[ch]), "other_success": bool(other[ch]),
                   "held": bool(held[ch])},
        "true_argmax": {"dist": float(dist[orc]), "own_success": bool(own[orc]), "held": bool(held[orc])},
        "best_by_dist": {"dist": float(dist[best]), "own_success": bool(own[best]), "held": bool(held[best])},
        "mean_of_K": {"dist": float(dist[:K].mean()), "own_success": float(own[:K].mean()),
                      "other_success": float(other[:K].mean()), "held": float(held[:K].mean())},
        "any_of_K_own_success": bool(own[:K].any()),
        **(_twin(r, K) if "score_twin" in r else {}),
        "expert": {"rank_imagined": int((imag[:K] > imag[K]).sum()), "rank_true": int((true[:K] > true[K]).sum()),
                   "dist": float(dist[K]), "own_success": bool(own[K]), "held": bool(held[K]),
                   "imagined_minus_chosen": float(imag[K] - imag[ch])},
    }


def _twin(r: dict, K: int) -> dict:
    """The posed twins' metrics over the K samples (``make_twin_scorer``)."""
    twin, true, dist = r["score_twin"][:K], r["score_true"][:K], r["dist"][:K]
    return {"twin": {"rho_twin_progress": _rho(twin, -dist), "rho_true_twin": _rho(true, twin),
                     "argmax_dist": float(dist[int(np.argmax(twin))]),
                     "hand_err_max": float(np.max(r["twin_hand_err"][:K])),
                     "rot_deg_mean": float(np.mean(r["twin_rot_deg"][:K]))}}


def summarise(rows: list[dict]) -> dict:
    def mean(get):
        v = [get(r) for r in rows]
        v = [float(x) for x in v if x is not None]
        return round(float(np.mean(v)), 4) if v else None

    return {"states": len(rows),
            "rho_imagined_true": mean(lambda r: r["rho_imagined_true"]),
            "rho_true_progress": mean(lambda r: r["rho_true_progress"]),
            "rho_imagined_progress": mean(lambda r: r["rho_imagined_progress"]),
            **{f"{who}_{m}": mean(lambda r, w=who, m=m: r[w][m])
               for who in ("chosen", "true_argmax", "best_by_dist", "mean_of_K", "expert")
               for m in ("dist", "own_success", "held")},
            "chosen_other_success": mean(lambda r: r["chosen"]["other_success"]),
            "any_of_K_own_success": mean(lambda r: r["any_of_K_own_success"]),
            "expert_rank_imagined": mean(lambda r: r["expert"]["rank_imagined"]),
            "expert_rank_true": mean(lambda r: r["expert"]["rank_true"]),
            **({f"twin_{m}": mean(lambda r, m=m: r["twin"][m]) for m in TWIN_METRICS}
               if rows and all("twin" in r for r in rows) else {})}


TWIN_METRICS = ("rho_twin_progress", "rho_true_twin", "argmax_dist", "hand_err_max", "rot_deg_mean")


def markdown(res: dict) -> str:
    K = res["K"]
    lines = markdown_head(f"Candidate fidelity: {res['env']}, `{res['ckpt']}`", res)
    lines += [f"{res['scenes']} scenes x start steps {res['starts']}, K = {K} prior samples + the expert's next "
              f"{res['H']} actions per state, held-out paraphrases. rho: Spearman over the K samples, mean over the "
              "states. dist: named block to pad midpoint after H steps (m). Success: the own instruction at any of "
              "the H steps.", "",
              "| start step | rho(imagined, true score) | rho(true score, progress) | rho(imagined, progress) | "
              "dist: chosen / mean of K / best of K / true-score argmax / expert | success: chosen / mean of K / "
              "expert | expert's rank of K+1 (0 = top), imagined / true |", "|---|---|---|---|---|---|---|"]

    def f(x, d=3):
        return "-" if x is None else f"{x:.{d}f}"

    for t0, s in res["by_start"].items():
        lines.append(f"| {t0} | {f(s['rho_imagined_true'], 2)} | {f(s['rho_true_progress'], 2)} | "
                     f"{f(s['rho_imagined_progress'], 2)} | {f(s['chosen_dist'])} / {f(s['mean_of_K_dist'])} / "
                     f"{f(s['best_by_dist_dist'])} / {f(s['true_argmax_dist'])} / {f(s['expert_dist'])} | "
                     f"{f(s['chosen_own_success'], 2)} / {f(s['mean_of_K_own_success'], 2)} / "
                     f"{f(s['expert_own_success'], 2)} | {f(s['expert_rank_imagined'], 1)} / "
                     f"{f(s['expert_rank_true'], 1)} |")
    if any("twin_rho_twin_progress" in s for s in res["by_start"].values()):
        lines += ["", "Posed twins (`--posed-twin`): each real end state re-posed with the home hand orientation by the "
                  "IK, as the approach scenes are.", "",
                  "| start step | rho(twin score, progress) | rho(true score, progress) | rho(true, twin score) | "
                  "dist: twin-score argmax / true-score argmax | real hand's rotation from home (deg) | "
                  "twin pad miss, max (m) |", "|---|---|---|---|---|---|---|"]
        for t0, s in res["by_start"].items():
            lines.append(f"| {t0} | {f(s['twin_rho_twin_progress'], 2)} | {f(s['rho_true_progress'], 2)} | "
                         f"{f(s['twin_rho_true_twin'], 2)} | {f(s['twin_argmax_dist'])} / {f(s['true_argmax_dist'])} | "
                         f"{f(s['twin_rot_deg_mean'], 1)} | {f(s['twin_hand_err_max'], 4)} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--env", default="pick", choices=["pick"],
                    help="progress (the named block's distance to the fingers) and the start steps are pick's")
    ap.add_argument("--split", default="train")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--starts", default="0,7,14", help="expert steps before each start state")
    ap.add_argument("--K", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--language-split", default="heldout_paraphrase")
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--posed-twin", action="store_true",
                    help="also score each real end state re-posed as the approach scenes pose the hand (home "
                         "orientation, IK); a fourth compiled program")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    try:
        starts = sorted({int(t) for t in a.starts.split(",") if t.strip()})
    except ValueError:
        starts = []
    if not starts or min(starts) < 0 or a.scenes < 1 or a.K < 2:
        print("error: --starts needs integers >= 0, --scenes >= 1 and --K >= 2", file=sys.stderr)
        return 2
    from jvf import language

    try:
        agent = mpc.load_agent(a.ckpt, "select", K=a.K)
        embed = language.TextTable(a.text_table).embed if a.text_table else language.embed
    except (mpc.AgentError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    env = envs.make(a.env, a.split)
    runner = mpc.Runner(env, agent, mpc.MPCConfig(image_size=agent.encoder.cfg.image_size))
    H, K, S = agent.H, a.K, a.scenes
    prov, t_start = provenance(), time.time()

    print(f"[candidate_fidelity] compiling + running the expert prefix ({S} scenes, {max(starts) + H} steps)",
          flush=True)
    key = jax.random.key(a.seed)
    states_all, acts = expert_prefix(env, max(starts) + H)(jax.random.split(jax.random.fold_in(key, 0), S))
    scene, start, expert_u = start_layout(starts, S, H, jax.device_get(acts))
    index = list(zip(scene.tolist(), start.tolist()))  # state b = (scene, start step)
    states = jax.tree_util.tree_map(lambda x: x[start, scene], states_all)
    info = jax.device_get(states.info)
    specs = np.asarray(info["spec"])
    bcol, wcol = np.asarray(info["scene"]["block_color"]), np.asarray(info["scene"]["bowl_color"])
    from envs import language as env_lang

    rng = np.random.default_rng(a.seed)
    scene_texts = []  # one paraphrase per scene (states 0 .. S-1 are the scenes at the first start), at every start
    for i in range(S):
        task = tasks.TASK_NAMES[int(specs[i][0])]
        scene_texts.append(mpc.instruction_text(specs[i], bcol[i], wcol[i],
                                                env_lang.sample_phrasing(rng, task, a.language_split), a.language_split))
    texts = [scene_texts[i] for i in scene]
    c = jnp.asarray(embed(texts), jnp.float32)  # [B, 384]

    print(f"[candidate_fidelity] compiling + scoring {K} prior samples + the expert chunk at {len(index)} states",
          flush=True)
    keys = jax.random.split(jax.random.fold_in(key, 1), len(index))
    u, imag = make_scorer(runner, K)(agent.encoder, agent.models, states, c, expert_u, keys)
    print(f"[candidate_fidelity] compiling + executing {len(index)} x {K + 1} chunks of {H} steps in MJX", flush=True)
    executed = make_executor(env, runner, keep_last=a.posed_twin)(agent.encoder, agent.models, states, u, c)
    if a.posed_twin:
        executed, last = executed
        rot = states_all.pipeline_state.site_xmat[0, scene, env.core.ee_site]  # [B, 3, 3]: each scene's reset pose
        print(f"[candidate_fidelity] compiling + scoring the posed twins of {len(index)} x {K + 1} end states",
              flush=True)
        executed = dict(executed, **make_twin_scorer(env, runner)(agent.encoder, agent.models, last, rot, c))
    out = jax.device_get(executed)
    imag = np.asarray(imag)
    if not (np.isfinite(imag).all() and np.isfinite(out["score_true"]).all()
            and np.isfinite(out.get("score_twin", 0.0)).all()):
        print("error: non-finite scores", file=sys.stderr)
        return 1
    rows = [dict(per_state(imag[b], {k: np.asarray(v[b]) for k, v in out.items()}, K), scene=int(index[b][0]),
                 start=int(index[b][1]), text=texts[b], spec=specs[b].tolist()) for b in range(len(index))]
    res = {"provenance": prov, "env": a.env, "split": a.split, "language_split": a.language_split, "ckpt": a.ckpt,
           "scenes": S, "starts": starts, "K": K, "H": H, "seed": a.seed,
           "posed_twin": a.posed_twin, "seconds_incl_compile": round(time.time() - t_start, 1),
           "overall": summarise(rows),
           "by_start": {str(t0): summarise([r for r in rows if r["start"] == t0]) for t0 in starts},
           "states": rows}
    for t0, s in res["by_start"].items():
        print(f"[candidate_fidelity] t0={t0}: {s}", flush=True)
    write_json_and_markdown(a.out, res, markdown(res))
    return 0


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    raise SystemExit(main())
