"""Teach the value to rank select's own candidates the way the simulator does (issue 7, item 2: what limits the closed
loop; issue 6: "smaller distance to the target object beats larger", "give a gradient far from success").

``experiments.candidate_fidelity`` found that in pick's approach phase select's score is uncorrelated with progress
to the named block across its K prior samples, and the approach-scene and distance-pair values (trained on posed
scenes and on expert states) did not change that. Both trained on states select never scores. This experiment
trains on exactly what select ranks: the imagined futures of its own prior samples, labelled by running every sample
in MJX.

    python -m experiments.candidate_value --ckpt checkpoints/pick --scenes 128 --starts 0,3,6,9,12 --rounds 2 \
        --K 16 --text-table .jvf_text/minilm_table.npz --work /tmp/candidate_value \
        --out experiments/results/candidate_value_pick_gpu.json
    python -m experiments.closed_loop --ckpt /tmp/candidate_value/agent/pick --env pick --planners select ...

Steps:
1. start states. Round 1: ``--scenes`` fresh pick scenes, the nominal scripted expert run ``t0`` steps into each for
   every ``t0`` in ``--starts`` (``candidate_fidelity.expert_prefix``). Round r > 1: from every round r - 1 state,
   the real state that the candidate the checkpoint's value chose (argmax of the imagined score over the K prior
   samples) reached after its H steps, so later rounds hold the off-expert states select's own choices lead to;
2. at every state, as ``jvf.planners.select`` does: the frame encoded, K flow-prior samples, each rolled out by the
   world model to z_hat_H; plus one more chunk, the expert's next H actions from the round-1 state (in later rounds
   a chunk from another state, labelled like the rest). Every chunk is then run in MJX from the state, open loop for
   H steps, its last frame rendered and encoded (z_true), and labelled: the distance d from the named block to the
   finger-pad midpoint at step H and the own instruction's success at any step (``candidate_fidelity.make_executor``);
3. the effective distance ``d_eff = d - success_bonus * success`` (a success beats every failure), and the
   checkpoint's value fine-tuned from its params with ``approach_value.finetune``:

       L = rank_weight * -log sigmoid(V(z_i, c) - V(z_j, c))  over candidates i, j of one state, d_eff_i + margin < d_eff_j
         + BCE(V(z, c_k), mean_e sigmoid(V0_e(z, c_k)))        over synthetic success / near-miss scenes, 16 instructions

   with c the state's own instruction in a train phrasing, z the imagined z_hat_H (and, with ``--real``, also the
   real z_true of the same candidates as further sets), V0 the checkpoint's value (distillation keeps what it said
   on success and near-miss states). ``--instr-weight w`` adds w x -log sigmoid(V(z, c_near) - V(z, c_far)) over one
   candidate's end latent and two blocks' pick instructions, the block nearer the pads winning (by more than the
   margin; the raw distance, without the success bonus: a lifted block is the one nearest the pads): the ranking above
   only ever scores the state's own instruction, so without these pairs nothing keeps the value telling the blocks'
   instructions apart away from success;
4. scored before and after on fresh scenes (seed + 1, held-out paraphrases, the same starts and rounds, the round-2
   states chosen by the checkpoint's value for both): per state rho(imagined score, -d_eff), the chosen candidate's
   distance and success against a random one of the K and the best of the K (``candidate_fidelity.per_state``), and
   over every candidate the share of block pairs whose nearer block's pick instruction scores higher;
5. the fine-tuned value saved (``--work``/value) with an agent dir (``--work``/agent/pick: the checkpoint's encoder,
   world model and prior, this value) for ``experiments.closed_loop``.

Compiles four programs (expert prefix, proposals, execution, the synthetic-scene generator) plus small ones (the
gather of the chosen end states, the encoder, the scorer, the train step). States are processed in chunks of
``--chunk`` (one compiled shape; the last chunk is padded).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from experiments import approach_value as av
from experiments import candidate_fidelity as cf
from experiments import common
from experiments import oracle_value as ov
from experiments.common import markdown_head, provenance, write_json_and_markdown

ROUND_KEYS = ("z_hat", "z_true", "dist", "dist_all", "own_success", "other_success", "held", "imag")


def block_pick_rows() -> np.ndarray:
    """-> int [NUM_BLOCKS]: the ALL_SPECS row of "pick block b", for each block b."""
    from envs import scene, tasks

    return np.array([int(np.nonzero((tasks.ALL_SPECS == (tasks.TASK_IDS["pick"], b, 0)).all(1))[0][0])
                     for b in range(scene.NUM_BLOCKS)])


def instr_pair_sampler(z: np.ndarray, dist_all: np.ndarray, rows: np.ndarray, margin: float):
    """The instruction pairs of ``approach_value.finetune``'s ``instr_pairs``: in one candidate's end latent, "pick
    the block nearer the pads" beats "pick the other one". z [n, M, N, D], dist_all [n, M, NB] (each block's distance
    to the pads), rows [n, NB] (text rows of each block's pick instruction) -> fn(rng, batch) drawing a state, a
    candidate and two different blocks; the pair's weight is 1 where their distances differ by more than margin."""
    n, M, NB = dist_all.shape

    def draw(rng: np.random.Generator, batch: int) -> dict:
        i, k = rng.integers(n, size=batch), rng.integers(M, size=batch)
        a = rng.integers(NB, size=batch)
        b = (a + 1 + rng.integers(NB - 1, size=batch)) % NB  # another block
        da, db = dist_all[i, k, a], dist_all[i, k, b]
        near, far = np.where(da <= db, a, b), np.where(da <= db, b, a)
        return {"z_i": z[i, k], "pos": rows[i, near], "neg": rows[i, far],
                "w_i": (np.abs(da - db) > margin).astype(np.float32)}

    return draw


def nearer_block_first(scores: np.ndarray, dist_all: np.ndarray, margin: float) -> dict:
    """scores, dist_all [n, M, NB] (V of each candidate under each block's pick instruction; each block's distance to
    the pads) -> the share of block pairs more than margin apart in which the nearer block's instruction scores
    higher (ties half), and the number of pairs."""
    NB = dist_all.shape[-1]
    a, b = np.nonzero(~np.eye(NB, dtype=bool))
    w = dist_all[..., a] + margin < dist_all[..., b]  # [n, M, P]: block a nearer
    ds = (scores[..., a] - scores[..., b])[w]
    return {"accuracy": float(np.mean((ds > 0) + 0.5 * (ds == 0))) if ds.size else None, "pairs": int(w.sum())}


def effective_distance(dist: np.ndarray, own_success: np.ndarray, bonus: float) -> np.ndarray:
    """dist [..] (m), own_success [..] bool -> [..] the distance with ``bonus`` subtracted where the chunk succeeded."""
    return np.asarray(dist, np.float32) - bonus * np.asarray(own_success, np.float32)


def candidate_scores(params, vcfg, z: np.ndarray, rows: np.ndarray, vecs: np.ndarray) -> np.ndarray:
    """z [n, M, N, D], rows [n, J] text rows of vecs -> [n, M, J]: every candidate of a state under each of the
    state's J texts (``oracle_value.score_all``: ensemble-mean V logits, as select scores)."""
    n, M = z.shape[:2]
    flat = ov.score_all(params, vcfg, z.reshape((n * M,) + z.shape[2:]), np.repeat(rows, M, axis=0), vecs)
    return flat.reshape(n, M, rows.shape[1])


def scored(params, vcfg, test: dict, vecs: np.ndarray, K: int, bonus: float, margin: float) -> dict:
    """``fidelity`` of the value on the test candidates plus "nearer_block_first" (``nearer_block_first``)."""
    s = candidate_scores(params, vcfg, test["z_hat"], np.concatenate([test["text_row"][:, None], test["block_rows"]],
                                                                     1), vecs)  # [n, M, 1 + NB]: own, then blocks
    res = fidelity(s[..., 0], test, K, bonus)
    res["nearer_block_first"] = nearer_block_first(s[..., 1:], test["dist_all"], margin)
    return res


def pad_to(n: int, chunk: int) -> np.ndarray:
    """-> int [ceil(n / chunk) * chunk]: 0 .. n-1, then the last index repeated (padding rows are dropped later)."""
    m = -(-n // chunk) * chunk
    return np.minimum(np.arange(m), n - 1)


def programs(env, runner, K: int) -> tuple:
    """-> (propose, execute): ``candidate_fidelity.make_scorer`` with the imagined latents and
    ``candidate_fidelity.make_executor`` with the end states and real latents, built once and shared by every
    ``collect`` call."""
    return cf.make_scorer(runner, K, latents=True), cf.make_executor(env, runner, keep_last=True, latents=True)


def collect(env, agent, progs: tuple, *, scenes: int, starts: list[int], rounds: int, K: int, chunk: int, seed: int,
            tx: ov.Texts, language_split: str, log=print) -> dict:
    """Steps 1 and 2 of the module docstring -> numpy dict over the n = rounds * len(starts) * scenes states:
    z_hat, z_true [n, K+1, N, D]; dist, own_success, other_success, held, imag (the checkpoint's imagined score)
    [n, K+1]; dist_all [n, K+1, NUM_BLOCKS]; text_row [n] (own instruction, ``language_split`` phrasing), block_rows
    [n, NUM_BLOCKS] (each block's pick instruction, same phrasing draw), cols [n, 16, 2], round, start, scene [n].
    progs: ``programs(env, runner, K)``."""
    import jax
    import jax.numpy as jnp

    from envs import tasks

    H, key = agent.H, jax.random.key(seed)
    log(f"[candidate_value] compiling + running the expert prefix ({scenes} scenes, {max(starts) + H} steps)")
    states_all, acts = cf.expert_prefix(env, max(starts) + H)(jax.random.split(jax.random.fold_in(key, 0), scenes))
    scene, start, expert_u = cf.start_layout(starts, scenes, H, jax.device_get(acts))
    states = jax.tree_util.tree_map(lambda x: x[start, scene], states_all)
    info = jax.device_get(states.info)
    cols = ov.instruction_colors({"block_color": np.asarray(info["scene"]["block_color"]),
                                  "bowl_color": np.asarray(info["scene"]["bowl_color"])})  # [B, 16, 2]
    own = tasks.spec_rows(np.asarray(info["spec"]))  # [B]
    if (own < 0).any():
        raise ValueError("a start state's instruction is not a scene instruction")
    rng = np.random.default_rng(seed)
    rows16 = tx.index(cols, language_split, rng)  # [B, 16]
    text_row, block_rows = rows16[np.arange(len(own)), own], rows16[:, block_pick_rows()]  # [B], [B, NUM_BLOCKS]
    c = jnp.asarray(tx.vecs[text_row])  # [B, text_dim]
    propose, execute = progs
    take = jax.jit(lambda tree, i: jax.tree_util.tree_map(lambda x: x[jnp.arange(len(i)), i], tree))  # [b, C] -> [b]
    B, idx = len(own), pad_to(len(own), chunk)
    out = {k: [] for k in ROUND_KEYS}
    for r in range(rounds):
        t_round = time.time()
        log(f"[candidate_value] round {r + 1}/{rounds}: {B} states x {K + 1} chunks, in {len(idx) // chunk} calls "
            f"of {chunk} states" + ("; the first call compiles" if r == 0 else ""))
        res, nxt = {k: [] for k in ROUND_KEYS}, []
        for i0 in range(0, len(idx), chunk):
            ib = jnp.asarray(idx[i0:i0 + chunk])
            st = jax.tree_util.tree_map(lambda x: x[ib], states)
            keys = jax.random.split(jax.random.fold_in(jax.random.fold_in(key, 1 + r), i0), chunk)
            u, imag, z_hat = propose(agent.encoder, agent.models, st, c[ib], jnp.asarray(expert_u)[ib], keys)
            ex, last = execute(agent.encoder, agent.models, st, u, c[ib])
            chosen = jnp.argmax(imag[:, :K], axis=1)  # [chunk]: what select picks under the checkpoint's value
            nxt.append(take(last, chosen))
            for k, v in (("z_hat", z_hat), ("z_true", ex["z"]), ("dist", ex["dist"]), ("imag", imag),
                         ("dist_all", ex["dist_all"]),
                         ("own_success", ex["own_success"]), ("other_success", ex["other_success"]),
                         ("held", ex["held"])):
                res[k].append(np.asarray(jax.device_get(v)))
        for k in ROUND_KEYS:
            out[k].append(np.concatenate(res[k])[:B])
        states = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs)[:B], *nxt)
        s = {k: float(np.mean(out[k][-1][:, :K])) for k in ("dist", "own_success", "held")}
        log(f"[candidate_value] round {r + 1}: mean over the K samples {s} ({time.time() - t_round:.0f} s)")
    data = {k: np.concatenate(v) for k, v in out.items()}
    if not all(np.isfinite(data[k]).all() for k in ("z_hat", "z_true", "dist", "dist_all", "imag")):
        raise FloatingPointError("non-finite latents, distances or scores in the collected candidates")
    R = rounds
    return dict(data, text_row=np.tile(text_row, R), block_rows=np.tile(block_rows, (R, 1)),
                cols=np.tile(cols, (R, 1, 1)), own=np.tile(own, R), round=np.repeat(np.arange(1, R + 1), B),
                start=np.tile(start, R), scene=np.tile(scene, R))


def fidelity(imag: np.ndarray, data: dict, K: int, bonus: float) -> dict:
    """imag [n, K+1] scores of the imagined candidates -> {"overall", "by_round": {r: ...}, "by_start": {t0: ...}}
    of ``candidate_fidelity.summarise``, plus rho(imagined, -d_eff) (progress with the success bonus)."""
    d_eff = effective_distance(data["dist"], data["own_success"], bonus)
    rows = []
    for b in range(len(imag)):
        r = {k: data[k][b] for k in ("dist", "own_success", "other_success", "held")}
        row = cf.per_state(imag[b], dict(r, score_true=imag[b]), K)  # score_true unused below
        row["rho_imagined_progress_eff"] = cf._rho(imag[b, :K], -d_eff[b, :K])
        rows.append(row)

    def summ(sel):
        sub = [rows[i] for i in np.nonzero(sel)[0]]
        s = cf.summarise(sub)
        keep = {k: s[k] for k in ("states", "rho_imagined_progress", "chosen_dist", "mean_of_K_dist",
                                  "best_by_dist_dist", "chosen_own_success", "mean_of_K_own_success",
                                  "any_of_K_own_success", "chosen_held", "mean_of_K_held", "chosen_other_success")}
        v = [x["rho_imagined_progress_eff"] for x in sub if x["rho_imagined_progress_eff"] is not None]
        keep["rho_imagined_progress_eff"] = round(float(np.mean(v)), 4) if v else None
        return keep

    n = len(rows)
    return {"overall": summ(np.ones(n, bool)),
            "by_round": {str(r): summ(data["round"] == r) for r in np.unique(data["round"]).tolist()},
            "by_start": {str(t): summ((data["start"] == t) & (data["round"] == 1))
                         for t in np.unique(data["start"]).tolist()}}


def markdown(res: dict) -> str:
    lines = markdown_head(f"Candidate-ranking value fine-tuning: pick, `{res['ckpt']}`", res)
    lines += [f"Fit: {res['scenes']} scenes x starts {res['starts']} x {res['rounds']} rounds = {res['fit_states']} "
              f"states, K = {res['K']} prior samples + 1 more chunk each, every chunk run in MJX. Test: "
              f"{res['test_scenes']} fresh scenes (seed + 1), held-out paraphrases. {res['steps']} steps, rank weight "
              f"{res['rank_weight']}, margin {res['margin']} m, success bonus {res['success_bonus']} m, real latents "
              f"{'too' if res['real'] else 'no'}, instruction-pair weight {res.get('instr_weight', 0.0)}. Nearer "
              "block first: over every candidate's imagined end latent, the share of block pairs whose distances to the "
              "pads differ by more than the margin in which the nearer block's pick instruction scores higher. "
              "rho: Spearman over the K samples of the imagined score with -d_eff, "
              "mean over states; dist: named block to pads after H steps (m); chosen = argmax imagined score.", "",
              "| value | test states | rho(imagined, progress) | chosen dist / random of K / best of K | success: "
              "chosen / random of K / any of K | held: chosen / random | nearer block first |",
              "|---|---|---|---|---|---|---|"]

    def f(x, d=3):
        return "-" if x is None else f"{x:.{d}f}"

    for name, key in (("checkpoint's", "before"), ("fine-tuned", "after")):
        nb = res[key].get("nearer_block_first", {})
        near = f"{f(nb.get('accuracy'))} ({nb.get('pairs')} pairs)" if nb else "-"
        for part, s in [("all", res[key]["overall"])] + [(f"round {r}", v) for r, v in res[key]["by_round"].items()]:
            lines.append(f"| {name} | {part} ({s['states']}) | {f(s['rho_imagined_progress_eff'], 2)} | "
                         f"{f(s['chosen_dist'])} / {f(s['mean_of_K_dist'])} / {f(s['best_by_dist_dist'])} | "
                         f"{f(s['chosen_own_success'], 2)} / {f(s['mean_of_K_own_success'], 2)} / "
                         f"{f(s['any_of_K_own_success'], 2)} | {f(s['chosen_held'], 2)} / {f(s['mean_of_K_held'], 2)} | "
                         f"{near if part == 'all' else ''} |")
    return "\n".join(lines) + "\n"


def parse_starts(text: str) -> list[int]:
    """'0,3,6' -> [0, 3, 6] (sorted, unique); ValueError on anything else or a negative step."""
    try:
        starts = sorted({int(t) for t in text.split(",") if t.strip()})
    except ValueError:
        raise ValueError(f"--starts {text!r}: need comma-separated integers") from None
    if not starts or starts[0] < 0:
        raise ValueError(f"--starts {text!r}: need integers >= 0")
    return starts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--split", default="train")
    ap.add_argument("--scenes", type=int, default=128)
    ap.add_argument("--test-scenes", type=int, default=32)
    ap.add_argument("--starts", default="0,3,6,9,12", help="expert steps before each round-1 start state")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--K", type=int, default=16)
    ap.add_argument("--chunk", type=int, default=128, help="states per compiled call")
    ap.add_argument("--mode-scenes", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=32, help="states (and mode scenes) per step")
    ap.add_argument("--rank-weight", type=float, default=1.0)
    ap.add_argument("--margin", type=float, default=0.01, help="m: pairs closer in d_eff than this are not ranked")
    ap.add_argument("--success-bonus", type=float, default=1.0, help="m subtracted from a succeeding chunk's distance")
    ap.add_argument("--real", action="store_true", help="also rank the real end-frame latents of the candidates")
    ap.add_argument("--instr-weight", type=float, default=0.0,
                    help="weight of the instruction pairs: in a candidate's end latent, the pick instruction of the "
                         "block nearer the pads beats another block's (0: off)")
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--work", required=True, help="folder for the fine-tuned value and the agent dir")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    try:
        starts = parse_starts(a.starts)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if min(a.scenes, a.test_scenes, a.rounds, a.chunk, a.mode_scenes, a.steps, a.batch) < 1 or a.K < 2 \
            or a.margin < 0 or a.success_bonus < 0 or not a.instr_weight >= 0:
        print("error: --K needs >= 2; the counts, --rounds, --chunk, --steps and --batch >= 1; --margin, "
              "--success-bonus and --instr-weight >= 0", file=sys.stderr)
        return 2
    import envs
    from envs import synth
    from experiments.synth_scenes import checkpoint_camera
    from jvf import checkpoint, evaluate, mpc, pipeline
    from jvf.language import embedder

    try:
        man = pipeline._read_manifest(Path(a.ckpt))
        if man.get("env", "pick") != "pick":
            raise ValueError(f"{a.ckpt!r} is a {man.get('env')!r} checkpoint; progress here is pick's (the named "
                             "block's distance to the fingers)")
        agent = mpc.load_agent(a.ckpt, "select", K=a.K)
        v_params, vcfg = pipeline.load_stage(a.ckpt, "value")
        tx = ov.Texts(embedder(a.text_table))
    except (mpc.AgentError, checkpoint.CheckpointError, pipeline.PipelineError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    env = envs.make("pick", a.split)
    runner = mpc.Runner(env, agent, mpc.MPCConfig(image_size=agent.encoder.cfg.image_size))
    prov, t_start, K = provenance(), time.time(), a.K
    kw = dict(K=K, chunk=a.chunk, tx=tx, starts=starts, rounds=a.rounds)
    progs = programs(env, runner, K)
    fit = collect(env, agent, progs, scenes=a.scenes, seed=a.seed, language_split="train", **kw)
    test = collect(env, agent, progs, scenes=a.test_scenes, seed=a.seed + 1, language_split="heldout_paraphrase",
                   **kw)
    t_collect = time.time() - t_start
    before = scored(v_params, vcfg, test, tx.vecs, K, a.success_bonus, a.margin)
    print(f"[candidate_value] the checkpoint's value on the test states: {before['overall']}", flush=True)

    camera = checkpoint_camera(man)
    mode = synth.generate("pick", a.split, a.mode_scenes, a.seed, image_size=agent.encoder.cfg.image_size,
                          camera=camera)
    enc_params, ecfg = pipeline.load_stage(a.ckpt, "encoder")
    print(f"[candidate_value] encoding {a.mode_scenes} synthetic mode scenes for the distillation term", flush=True)
    z_mode = evaluate._encode_all(enc_params, ecfg, mode["image"])
    d_fit = effective_distance(fit["dist"], fit["own_success"], a.success_bonus)
    z_fit, d_sets, rows, d_all, b_rows = fit["z_hat"], d_fit, fit["text_row"], fit["dist_all"], fit["block_rows"]
    if a.real:
        z_fit = np.concatenate([z_fit, fit["z_true"]])
        d_sets, rows = np.concatenate([d_fit, d_fit]), np.concatenate([rows, rows])
        d_all, b_rows = np.concatenate([d_all, d_all]), np.concatenate([b_rows, b_rows])
    pairs = instr_pair_sampler(z_fit, d_all, b_rows, a.margin) if a.instr_weight > 0 else None
    params, last = av.finetune(v_params, vcfg, z_fit, d_sets, rows, z_mode, ov.instruction_colors(mode), tx,
                               steps=a.steps, batch=a.batch, rank_weight=a.rank_weight, margin=a.margin, lr=a.lr,
                               seed=a.seed, log=lambda m: print(m.replace("approach_value", "candidate_value"),
                                                                flush=True), instr_pairs=pairs,
                               instr_weight=a.instr_weight)
    after = scored(params, vcfg, test, tx.vecs, K, a.success_bonus, a.margin)
    print(f"[candidate_value] fine-tuned: {after['overall']}", flush=True)
    work = Path(a.work)
    metrics = {"steps_done": a.steps, **last, "rho_after": after["overall"]["rho_imagined_progress_eff"]}
    checkpoint.save(str(work / "value"), a.steps, params, vcfg, metrics=metrics,
                    extra={"command": prov["command"], "git_revision": prov.get("git_revision"), "from": a.ckpt})
    agent_dir = common.link_agent_dir(a.ckpt, {"value": work / "value"}, work / "agent" / "pick",
                                      note={"value_note": "the checkpoint's value fine-tuned by "
                                                          "experiments.candidate_value"})
    res = {"provenance": prov, "ckpt": a.ckpt, "split": a.split, "camera": camera, "scenes": a.scenes,
           "test_scenes": a.test_scenes, "starts": starts, "rounds": a.rounds, "K": K, "H": agent.H,
           "fit_states": int(len(fit["dist"])), "test_states": int(len(test["dist"])), "mode_scenes": a.mode_scenes,
           "steps": a.steps, "batch": a.batch, "rank_weight": a.rank_weight, "margin": a.margin,
           "success_bonus": a.success_bonus, "real": a.real, "instr_weight": a.instr_weight, "lr": a.lr,
           "seed": a.seed, "agent_dir": str(agent_dir),
           "fit_labels": {"mean_dist_K": float(fit["dist"][:, :K].mean()),
                          "own_success_K": float(fit["own_success"][:, :K].mean()),
                          "ranked_pairs_per_state": float(av.pair_weights(d_fit, a.margin).sum(1).mean())},
           "last_batch": last, "before": before, "after": after, "seconds_collect": round(t_collect, 1),
           "seconds_incl_compile": round(time.time() - t_start, 1)}
    write_json_and_markdown(a.out, res, markdown(res))
    return 0


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    raise SystemExit(main())
