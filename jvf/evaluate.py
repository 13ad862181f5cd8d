"""Offline metrics of a trained checkpoint directory on the dataset's HELD-OUT episodes (never trained on).

    python -m jvf.evaluate --ckpt checkpoints/drawer --data data/drawer --out experiments/results/offline_drawer.json

World model (RQ3):   latent L1 of the rollout at horizons 1, 5, 10 against the copy-last-latent baseline.
Encoder:             linear-probe R^2 (ridge on the flattened frozen tokens) of end-effector position, gripper,
                     the position of the block of each colour, and drawer opening, against a random-init encoder
                     of the same architecture.
Value:               success AUC over every (state, scene instruction) pair, on real latents and on latents imagined
                     by the world model; own-instruction-ranks-first rate in success states; Spearman rho of
                     V(z_t, c) with t along successful episodes. On request (``value_train``) the same on
                     training episodes, for the generalisation gap.
Prior:               min-over-K L2 between K sampled chunks and the true chunk, against K Gaussian CEM-initial
                     samples and K samples of a Gaussian fitted to the data; share of sampled actions within bounds;
                     the same statistic at 1, 2, 5, 10 and 20 flow steps.
"""
from __future__ import annotations

import argparse
import functools
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jvf import encoder as enc
from jvf import flow as flow_mod
from jvf import pipeline
from jvf import value as value_mod
from jvf import world_model as wm

ACTION_HIGH = np.array([0.05, 0.05, 0.05, 0.2, 0.2, 0.2, 1.0], np.float32)


# --------------------------------------------------------------------------------------------------------------------
# Plain statistics (numpy)
# --------------------------------------------------------------------------------------------------------------------
def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """ROC AUC by the rank-sum formula, ties averaged. NaN when only one class is present."""
    scores = np.asarray(scores, np.float64).ravel()
    labels = np.asarray(labels).astype(bool).ravel()
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(scores, kind="mergesort")
    ranks = np.empty(len(scores), np.float64)
    s_sorted = scores[order]
    i = 0
    while i < len(s_sorted):  # average ranks over ties
        j = i
        while j + 1 < len(s_sorted) and s_sorted[j + 1] == s_sorted[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation (Pearson on average ranks). NaN for constant input."""
    def rank(v):
        v = np.asarray(v, np.float64)
        order = np.argsort(v, kind="mergesort")
        r = np.empty(len(v))
        r[order] = np.arange(len(v), dtype=np.float64)
        for val in np.unique(v):  # average ties
            m = v == val
            r[m] = r[m].mean()
        return r

    rx, ry = rank(x), rank(y)
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate k / n."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, float(c - h)), min(1.0, float(c + h)))  # clipped: k = 0 or n gives c - h = -1e-17 or so


RIDGE_LAMBDAS = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)  # the probe's grid, in units of the train-set size


def _ridge_fits(x_tr, y_tr, lams) -> tuple:
    """Ridge weights on standardised features for every lambda of ``lams`` from one eigendecomposition.
    x_tr [M, F], y_tr [M, k] -> (mu [F], sd [F], y_mu [k], [w [F, k] per lambda])."""
    x = np.asarray(x_tr, np.float64)
    mu, sd = x.mean(0), x.std(0) + 1e-6
    x = (x - mu) / sd
    y_mu = np.asarray(y_tr, np.float64).mean(0)
    y = np.asarray(y_tr, np.float64) - y_mu
    M, F = x.shape
    if F <= M:  # primal: (X'X + lam M I) w = X'y
        evals, V = np.linalg.eigh(x.T @ x)
        proj = V.T @ (x.T @ y)  # [F, k]
        ws = [V @ (proj / (evals + lam * M)[:, None]) for lam in lams]
    else:  # dual: w = X' (XX' + lam M I)^-1 y
        evals, U = np.linalg.eigh(x @ x.T)
        proj = U.T @ y  # [M, k]
        ws = [x.T @ (U @ (proj / (evals + lam * M)[:, None])) for lam in lams]
    return mu, sd, y_mu, ws


def _r2(pred, y_te) -> np.ndarray:
    sse = ((pred - y_te) ** 2).sum(0)
    sst = ((y_te - y_te.mean(0)) ** 2).sum(0)
    return 1.0 - sse / np.maximum(sst, 1e-12)


def ridge_r2(x_tr, y_tr, x_te, y_te, lam: float = 1e-2) -> np.ndarray:
    """Ridge regression fitted on train, R^2 per target dim on test. x [M, F], y [M, k] -> [k]."""
    mu, sd, y_mu, (w,) = _ridge_fits(x_tr, y_tr, (lam,))
    pred = ((np.asarray(x_te, np.float64) - mu) / sd) @ w + y_mu
    return _r2(pred, np.asarray(y_te, np.float64))


def ridge_r2_cv(x_tr, y_tr: dict, groups, x_te, y_te: dict, lams=RIDGE_LAMBDAS, folds: int = 4) -> dict:
    """Ridge probes with lambda chosen per target by cross-validation over *groups* of the train set (episodes:
    frames of one episode share its layout, so frame-level folds would reward memorising layouts), then refitted on
    all of train. One eigendecomposition per fit serves every lambda and target.

    x_tr [M, F], y_tr {name: [M, k]}, groups [M], x_te [M', F], y_te {name: [M', k]} ->
      {name: (R^2 per dim on test [k], the chosen lambda)}. The CV score of a lambda is the mean R^2 over the dims
      that vary in each held-out fold.
    """
    names = list(y_tr)
    cols = np.cumsum([0] + [np.asarray(y_tr[n]).shape[1] for n in names])
    Y = np.concatenate([np.asarray(y_tr[n], np.float64) for n in names], 1)  # [M, sum k]
    groups = np.asarray(groups)
    uniq = np.unique(groups)
    score = np.zeros((len(names), len(lams)))
    if len(uniq) >= 2 and len(lams) > 1:
        fold_of = {g: i % min(folds, len(uniq)) for i, g in enumerate(np.random.default_rng(0).permutation(uniq))}
        f = np.array([fold_of[g] for g in groups])
        for i in range(f.max() + 1):
            tr, va = f != i, f == i
            mu, sd, y_mu, ws = _ridge_fits(x_tr[tr], Y[tr], lams)
            xv = (np.asarray(x_tr[va], np.float64) - mu) / sd
            for li, w in enumerate(ws):
                r2 = _r2(xv @ w + y_mu, Y[va])
                for ni in range(len(names)):
                    part, keep = r2[cols[ni]:cols[ni + 1]], Y[va, cols[ni]:cols[ni + 1]].std(0) > 1e-6
                    score[ni, li] += part[keep].mean() if keep.any() else 0.0
    best = score.argmax(1)  # [names]; lams[0] without CV
    mu, sd, y_mu, ws = _ridge_fits(x_tr, Y, lams)
    xt = (np.asarray(x_te, np.float64) - mu) / sd
    out = {}
    for ni, n in enumerate(names):
        w = ws[best[ni]][:, cols[ni]:cols[ni + 1]]
        out[n] = (_r2(xt @ w + y_mu[cols[ni]:cols[ni + 1]], np.asarray(y_te[n], np.float64)), float(lams[best[ni]]))
    return out


# --------------------------------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------------------------------
def _encode_all(enc_params, ecfg, frames: np.ndarray, chunk: int = 512) -> np.ndarray:
    return pipeline.encode_in_chunks(enc_params, ecfg, np.asarray(frames), chunk)


# The models' jitted forms take their params as arguments (not closed over: constants baked into a program would
# compile it anew for every checkpoint and every call), and run in chunks of one shape (``pipeline.map_in_chunks``).
# So each program compiles once per config and shape, and the persistent cache serves later runs.
@functools.partial(jax.jit, static_argnums=1)
def _scores_jit(v_params, vcfg, z, texts):  # z [B, N, D], texts [B, L, 384] -> V [B, L] (each state, its L texts)
    return jax.vmap(lambda zz, cc: jax.vmap(lambda c1: value_mod.score(v_params, vcfg, zz, c1))(cc))(z, texts)


@functools.partial(jax.jit, static_argnums=1)
def _rollout_jit(wm_params, wcfg, z0, s0, a):  # z0 [B, N, D], s0 [B, S], a [B, H, 7] -> z_hat [B, H, N, D]
    return jax.vmap(lambda zz, ss, aa: wm.rollout(wm_params, wcfg, zz, ss, aa))(z0, s0, a)


@functools.partial(jax.jit, static_argnums=(1, 5, 6))
def _prior_samples_jit(f_params, fcfg, keys, z, s, n: int, K: int):  # keys [C], z [C, N, D], s [C, S]
    # -> K chunks per start [C, K, H, 7], with n flow steps
    return jax.vmap(lambda k, zz, ss: jax.vmap(lambda kk: flow_mod.sample(f_params, fcfg, kk, zz, ss, n))(
        jax.random.split(k, K)))(keys, z, s)


def world_model_metrics(wm_params, wcfg, enc_params, ecfg, held: dict, *, horizons=(1, 5, 10), windows: int = 256,
                        seed: int = 0) -> dict:
    Hmax = min(max(horizons), int(np.asarray(held["valid"]).max()), wcfg.max_steps)
    horizons = [h for h in horizons if h <= Hmax]
    ep, t = pipeline.sample_starts(jax.random.key(seed), held["valid"], Hmax, windows)
    w = pipeline.gather_window(held, ep, t, Hmax)
    z = _encode_all(enc_params, ecfg, np.asarray(w["frames"]).reshape((-1,) + w["frames"].shape[2:]))
    z = jnp.asarray(z.reshape((windows, Hmax + 1) + z.shape[1:]))  # [B, Hmax+1, N, D]
    z_hat = _rollout_jit(wm_params, wcfg, z[:, 0], w["s"][:, 0], w["a"])  # [B, Hmax, N, D]
    out = {}
    for h in horizons:
        model = float(jnp.abs(z_hat[:, h - 1] - z[:, h]).mean())
        copy = float(jnp.abs(z[:, 0] - z[:, h]).mean())
        out[f"h{h}"] = {"model_l1": model, "copy_last_l1": copy, "ratio": model / max(copy, 1e-12)}
    out["windows"] = windows
    return out


def positions_by_color(pos: np.ndarray, colors: np.ndarray) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """pos [M, k, d] of k objects, colors [M, k] their colour indices (each colour at most once per scene) ->
    {colour: (present [M] bool, position [M, d], zero where absent)} for every colour that appears."""
    out = {}
    for c in np.unique(colors):
        hit = colors == c  # [M, k]
        present = hit.any(1)
        x = np.take_along_axis(pos, hit.argmax(1)[:, None, None], 1)[:, 0]
        out[int(c)] = (present, np.where(present[:, None], x, 0.0))
    return out


def blocks_by_color(objects: np.ndarray, block_colors: np.ndarray) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The position of the block of each palette colour: a target an image can identify. (A block's INDEX is not
    visible: index -> colour and index -> place are drawn afresh per episode, so "block 0's xyz" is not a function
    of the frame.)  objects [M, 10] (block xyz x3, drawer), block_colors [M, 3] colour index of each block ->
    {colour: (present [M] bool, xyz [M, 3], zero where absent)} for every colour that appears."""
    return positions_by_color(objects[:, :9].reshape(-1, 3, 3), block_colors)


def probe_metrics(enc_params, ecfg, train: dict, held: dict, *, n_train: int = 8192, n_test: int = 2048,
                  seed: int = 0) -> dict:
    """Ridge probes on the flattened frozen tokens, trained encoder against a random-init one. Targets: ee xyz,
    gripper, drawer opening; ``blocks_xyz_by_color``: the xyz of the block of each palette colour, fitted and
    scored on the frames whose scene holds that colour (mean R^2 over colours seen in at least 2 training and 2
    held-out episodes; per colour under ``..._per_color``); ``blocks_xyz_by_index``: block i's xyz, kept for
    comparison with older results although the frame cannot identify it (see :func:`blocks_by_color`)."""
    from envs.splits import COLOR_NAMES  # lazily: importing envs loads MuJoCo

    def frames_targets(d, n, key):
        ep, t = pipeline.sample_starts(key, d["valid"] + 1, 1, n)
        fr = np.asarray(d["images"][ep, t])
        s = np.asarray(d["states"][ep, t])
        o = np.asarray(d["objects"][ep, t])
        by_color = blocks_by_color(o, np.asarray(d["block_colors"])[np.asarray(ep)])
        return fr, {"ee_xyz": s[:, :3], "gripper": s[:, 6:7], "blocks_xyz_by_index": o[:, :9],
                    "drawer": o[:, 9:10]}, np.asarray(ep), by_color

    k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
    fr_tr, y_tr, ep_tr, col_tr = frames_targets(train, n_train, k1)
    fr_te, y_te, ep_te, col_te = frames_targets(held, n_test, k2)
    # a colour is scored only where both sides see it in at least 2 episodes (2 layouts): a block seen in one held-out
    # episode barely moves, and R^2 over that near-zero variance says nothing
    colors = [c for c in col_tr if c in col_te and col_te[c][0].sum() >= 8
              and len(np.unique(ep_tr[col_tr[c][0]])) >= 2 and len(np.unique(ep_te[col_te[c][0]])) >= 2]
    rand_params = enc.init(k3, ecfg)
    out = {}
    for name, p in (("trained", enc_params), ("random", rand_params)):
        x_tr = _encode_all(p, ecfg, fr_tr).reshape(n_train, -1)
        x_te = _encode_all(p, ecfg, fr_te).reshape(n_test, -1)
        live = [k for k in y_tr if float(y_te[k].std()) >= 1e-6]  # e.g. the drawer never moves in some datasets
        fits = ridge_r2_cv(x_tr, {k: y_tr[k] for k in live}, ep_tr, x_te, {k: y_te[k] for k in live})
        out[name] = {k: (float(np.mean(fits[k][0][y_te[k].std(0) > 1e-6])) if k in fits else None) for k in y_tr}
        out[f"{name}_lambda"] = {k: fits[k][1] for k in live}
        per = {}
        for c in colors:
            (m_tr, y_c_tr), (m_te, y_c_te) = col_tr[c], col_te[c]
            r2, lam = ridge_r2_cv(x_tr[m_tr], {"xyz": y_c_tr[m_tr]}, ep_tr[m_tr], x_te[m_te],
                                  {"xyz": y_c_te[m_te]})["xyz"]
            keep = y_c_te[m_te].std(0) > 1e-6
            per[COLOR_NAMES[c]] = {"r2": float(r2[keep].mean()) if keep.any() else None, "lambda": lam,
                                   "test_frames": int(m_te.sum())}
        scores = [v["r2"] for v in per.values() if v["r2"] is not None]
        out[name]["blocks_xyz_by_color"] = float(np.mean(scores)) if scores else None
        out[f"{name}_blocks_xyz_per_color"] = per
    out["n_train"], out["n_test"] = n_train, n_test
    return out


def value_metrics(v_params, vcfg, wm_params, wcfg, enc_params, ecfg, held: dict, *, H: int, seed: int = 0,
                  max_states: int = 4096) -> dict:
    valid = np.asarray(held["valid"])
    E, T1 = held["states"].shape[:2]
    ee, tt = np.nonzero(np.arange(T1)[None] <= valid[:, None])  # every valid state
    rng = np.random.default_rng(seed)
    if len(ee) > max_states:
        pick = rng.choice(len(ee), max_states, replace=False)
        ee, tt = ee[pick], tt[pick]
    frames = np.asarray(held["images"])[ee, tt]
    z = _encode_all(enc_params, ecfg, frames)  # [M, N, D] (host)
    texts = jnp.asarray(held["text"])  # [E, 16, 384]

    def scores_for(zs, eps):  # zs [M, N, D], eps [M] -> V under each of the episode's 16 texts [M, 16] (host)
        return pipeline.map_in_chunks(lambda zz, ee: _scores_jit(v_params, vcfg, zz, texts[ee]), (zs, eps), 256)

    labels = np.asarray(held["success"])[ee, tt]  # [M, 16]
    s_real = scores_for(z, ee)
    out = {"auc_real": auc(s_real, labels), "states": int(len(ee)), "positives": int(labels.sum())}
    own = np.asarray(held["instruction"])[ee]
    own_label = labels[np.arange(len(ee)), own]
    out["auc_real_own_instruction"] = auc(s_real[np.arange(len(ee)), own], own_label)
    succ = own_label
    if succ.any():
        top = s_real[succ].argmax(1)
        out["own_ranks_first"] = float((top == own[succ]).mean())
        out["top_is_a_success"] = float(labels[succ][np.arange(int(succ.sum())), top].mean())
        out["success_states"] = int(succ.sum())
        # Where the own instruction is not first, is the winner the same task on another object (a grounding miss,
        # e.g. the wrong colour) or another task?
        from envs.tasks import ALL_SPECS

        task = np.asarray(ALL_SPECS)[:, 0]
        miss = top != own[succ]
        same = task[top[miss]] == task[own[succ][miss]]
        out["not_first_same_task_other_object"] = float(same.mean()) if miss.any() else None
        out["not_first_other_task"] = float((~same).mean()) if miss.any() else None
    # Imagined latents: roll out from t - k with the data's actions, k uniform in 1..H (where t - k >= 0).
    k = np.minimum(rng.integers(1, H + 1, size=len(ee)), tt)
    im = k >= 1
    if im.any() and wm_params is not None:
        e_i, t_i, k_i = ee[im], tt[im], k[im]
        start = t_i - k_i
        acts = np.asarray(held["actions"])
        T = acts.shape[1]
        idx = np.clip(start[:, None] + np.arange(H)[None], 0, T - 1)
        u = acts[e_i[:, None], idx]  # [M', H, 7] (steps past k are never looked at)
        z0 = _encode_all(enc_params, ecfg, np.asarray(held["images"])[e_i, start])  # [M', N, D]
        s0 = np.asarray(held["states"])[e_i, start]

        def at_k(zz, ss, uu, kk):  # the rollout's latent after kk steps [B, N, D]
            r = _rollout_jit(wm_params, wcfg, zz, ss, uu)  # [B, H, N, D]
            return jnp.take_along_axis(r, (kk - 1)[:, None, None, None], 1)[:, 0]

        zh = pipeline.map_in_chunks(at_k, (z0, s0, u, k_i), 256)  # [M', N, D]
        s_im = scores_for(zh, e_i)
        out["auc_imagined"] = auc(s_im, labels[im])
        out["imagined_states"] = int(im.sum())
        if "objects" in held:
            out["nearer_block_first_imagined"] = nearer_block_accuracy(s_im, held, e_i, t_i)
    if "objects" in held:
        out["nearer_block_first_real"] = nearer_block_accuracy(s_real, held, ee, tt)
    # Progress along successful episodes, own instruction, t = 0 .. first_success.
    fs = np.asarray(held["first_success"])
    rhos = []
    eps = np.nonzero(fs >= 2)[0][:64]
    if len(eps):  # every frame of these episodes up to the first success, scored in one pass, then split by episode
        e_f = np.concatenate([np.full(fs[e] + 1, e) for e in eps])
        t_f = np.concatenate([np.arange(fs[e] + 1) for e in eps])
        zs = _encode_all(enc_params, ecfg, np.asarray(held["images"])[e_f, t_f])
        own_f = np.asarray(held["instruction"])[e_f]  # [F]
        v_all = pipeline.map_in_chunks(  # V under the own text only (texts [B, 1, 384]) -> [F]
            lambda zz, ee, oo: _scores_jit(v_params, vcfg, zz, texts[ee, oo][:, None]), (zs, e_f, own_f), 256)[:, 0]
        for v in np.split(v_all, np.cumsum(fs[eps] + 1)[:-1]):
            rhos.append(spearman(v, np.arange(len(v))))
    rhos = [r for r in rhos if np.isfinite(r)]
    out["progress_spearman_mean"] = float(np.mean(rhos)) if rhos else None
    out["progress_episodes"] = len(rhos)
    return out


def nearer_block_accuracy(scores: np.ndarray, held: dict, ep: np.ndarray, t: np.ndarray, margin: float = 0.02
                          ) -> dict:
    """The approach signal the distance pairs teach (``jvf.pipeline.distance_pair_indices``), scored: in states
    before their episode's first success, for every two instructions of the episode's task that name different
    blocks, with hand-to-block distances apart by at least ``margin`` m, how often the instruction whose block is
    nearer the hand scores higher. scores [M, 16] (V under each scene instruction), ep, t [M] -> {"accuracy", "pairs",
    "states"} (accuracy None where no pair qualifies, e.g. drawer)."""
    from envs.tasks import ALL_SPECS

    task, block = np.asarray(ALL_SPECS[:, 0]), np.asarray(ALL_SPECS[:, 1])
    fs = np.asarray(held["first_success"])[ep]
    keep = (fs < 0) | (t < fs)
    own_task = task[np.asarray(held["instruction"])[ep]]  # [M]
    hand = np.asarray(held["states"])[ep, t, :3]  # [M, 3]
    blocks = np.asarray(held["objects"])[ep, t, :9].reshape(-1, 3, 3)  # [M, 3 blocks, 3]
    d = np.linalg.norm(blocks - hand[:, None], axis=-1)[:, block]  # [M, 16]: hand to each row's block
    rows = (task[None] == own_task[:, None]) & (task[None] > 0) & keep[:, None]  # [M, 16]
    pair = rows[:, :, None] & rows[:, None, :] & (block[:, None] != block[None, :])[None] \
        & (d[:, :, None] + margin <= d[:, None, :])  # [M, j_near, j_far]
    n = int(pair.sum())
    if not n:
        return {"accuracy": None, "pairs": 0, "states": 0}
    right = (scores[:, :, None] > scores[:, None, :]) & pair
    return {"accuracy": float(right.sum() / n), "pairs": n, "states": int(pair.any((1, 2)).sum())}


def prior_metrics(f_params, fcfg, enc_params, ecfg, held: dict, *, K: int = 64, chunks: int = 256,
                  steps=(1, 2, 5, 10, 20), cem_init_std=None, seed: int = 0) -> dict:
    """cem_init_std: a number or 7 (per action dimension); None is CEM's default, V-JEPA 2-AC's (0.05 in xyz, 1 on
    the gripper; until session 40 this metric used 0.05 in every dimension)."""
    from jvf.planners import cem as cem_mod

    std = np.asarray(cem_mod.per_dim(cem_mod.VJEPA2_INIT_STD if cem_init_std is None else cem_init_std,
                                     "cem_init_std"), np.float32)  # [7]
    H = fcfg.H
    key = jax.random.key(seed)
    ep, t = pipeline.sample_starts(key, held["valid"], H, chunks)
    tt = t[:, None] + jnp.arange(H)[None]
    u_true = np.asarray(held["actions"][ep[:, None], tt])  # [C, H, 7]
    z = jnp.asarray(_encode_all(enc_params, ecfg, np.asarray(held["images"][ep, t])))
    s = held["states"][ep, t]

    def min_l2(samples):  # [C, K, H, 7] -> mean over chunks of min_k ||u_k - u||
        d = np.sqrt(((samples - u_true[:, None]) ** 2).sum((-1, -2)))
        return float(d.min(1).mean())

    out = {"K": K, "chunks": chunks, "flow_steps": {}}
    for n in steps:
        u = np.asarray(_prior_samples_jit(f_params, fcfg, jax.random.split(jax.random.fold_in(key, n), chunks), z, s,
                                          n, K))
        out["flow_steps"][str(n)] = {"min_l2": min_l2(u), "in_bounds": float((np.abs(u) <= ACTION_HIGH + 1e-6).mean())}
    rng = np.random.default_rng(seed)
    g = np.clip(rng.normal(0.0, std, (chunks, K, H, 7)), -ACTION_HIGH, ACTION_HIGH)
    g[..., 3:6] = 0.0  # CEM's fix_rotation default
    out["cem_initial_gaussian"] = {"min_l2": min_l2(g), "std": std.tolist()}
    valid = np.asarray(held["valid"])
    acts = np.concatenate([np.asarray(held["actions"][e, :valid[e]]) for e in range(len(valid))])
    mu, sd = acts.mean(0), acts.std(0)
    g2 = rng.normal(mu, sd, (chunks, K, H, 7))
    out["fitted_gaussian"] = {"min_l2": min_l2(g2), "in_bounds": float((np.abs(g2) <= ACTION_HIGH).mean())}
    return out


TRAIN_FIT_EPISODES = 20  # "value_train": how many training episodes (the first ones) are scored


def evaluate(ckpt: str, data_dir: str, *, text_table: str | None = None, what=("wm", "probe", "value", "prior"),
             seed: int = 0, heldout_fraction: float | None = None) -> dict:
    """``heldout_fraction`` None: the checkpoint's own split of its training data (the last episodes are held out).
    On a dataset the checkpoint never saw (another seed), any fraction is fair, e.g. 0.5 for a larger test set."""
    from jvf import data as data_mod

    if heldout_fraction is not None and not 0.0 < heldout_fraction < 1.0:
        raise ValueError(f"heldout_fraction must be in (0, 1), got {heldout_fraction}")
    ds = data_mod.Dataset(data_dir)
    man = pipeline._read_manifest(pipeline.Path(ckpt))
    pipeline.require_same_camera(man, ds, repr(str(ckpt)), data_dir)
    frac = heldout_fraction if heldout_fraction is not None else \
        float(man.get("configs", {}).get("fields", {}).get("heldout_fraction", 0.1))
    train_eps, held_eps = pipeline.split_episodes(len(ds), frac)
    if len(held_eps) == 0:
        raise pipeline.PipelineError("the dataset has no held-out episodes")
    from jvf.language import embedder

    embed = embedder(text_table)
    held = pipeline.load_device_data(ds, held_eps, embed)
    enc_params, ecfg = pipeline.load_stage(ckpt, "encoder")
    out: dict = {"ckpt": ckpt, "data": data_dir, "heldout_episodes": int(len(held_eps)), "heldout_fraction": frac,
                 "same_data_as_training": man.get("data_digest") == pipeline.dataset_digest(ds)}
    wm_params = wcfg = None
    if pipeline.stage_done(pipeline.Path(ckpt), "world_model"):
        wm_params, wcfg = pipeline.load_stage(ckpt, "world_model")
    if "wm" in what and wm_params is not None:
        print("[jvf] evaluate: world model", flush=True)
        out["world_model"] = world_model_metrics(wm_params, wcfg, enc_params, ecfg, held, seed=seed)
    if "probe" in what:
        print("[jvf] evaluate: linear probes", flush=True)
        n_tr = min(8192, int(np.asarray(ds.valid_steps[train_eps]).sum()))
        tr = pipeline.load_device_data(ds, train_eps[: max(1, min(len(train_eps), 400))], embed)
        out["probe"] = probe_metrics(enc_params, ecfg, tr, held, n_train=max(64, n_tr), n_test=2048, seed=seed)
    if any(w in what for w in ("value", "value_train")) and pipeline.stage_done(pipeline.Path(ckpt), "value"):
        v_params, vcfg = pipeline.load_stage(ckpt, "value")
    if "value" in what and pipeline.stage_done(pipeline.Path(ckpt), "value"):
        print("[jvf] evaluate: value", flush=True)
        out["value"] = value_metrics(v_params, vcfg, wm_params, wcfg, enc_params, ecfg, held, H=vcfg.horizon,
                                     seed=seed)
    if "value_train" in what and pipeline.stage_done(pipeline.Path(ckpt), "value"):
        # The same metrics on training episodes (real latents only): the gap to the held-out ones is overfitting.
        print(f"[jvf] evaluate: value on {min(TRAIN_FIT_EPISODES, len(train_eps))} training episodes", flush=True)
        tr = pipeline.load_device_data(ds, train_eps[:TRAIN_FIT_EPISODES], embed)
        out["value_train_episodes"] = value_metrics(v_params, vcfg, None, None, enc_params, ecfg, tr,
                                                    H=vcfg.horizon, seed=seed)
        out["value_train_episodes"]["episodes"] = int(min(TRAIN_FIT_EPISODES, len(train_eps)))
    if "prior" in what and pipeline.stage_done(pipeline.Path(ckpt), "prior"):
        print("[jvf] evaluate: prior", flush=True)
        f_params, fcfg = pipeline.load_stage(ckpt, "prior")
        out["prior"] = prior_metrics(f_params, fcfg, enc_params, ecfg, held, seed=seed)
    return out


def main(argv=None) -> int:
    from experiments.common import provenance, write_json

    ap = argparse.ArgumentParser(prog="python -m jvf.evaluate", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--what", default="wm,probe,value,prior",
                    help="any of wm, probe, value, prior, and value_train (the value metrics on the first "
                         f"{TRAIN_FIT_EPISODES} training episodes, real latents: the train/held-out gap)")
    ap.add_argument("--heldout-fraction", type=float, default=None,
                    help="share of the dataset's last episodes to evaluate on (default: the checkpoint's training "
                         "split); use another seed's dataset to raise it fairly")
    ap.add_argument("--update-manifest", action="store_true",
                    help="also record the metrics under 'evaluation' in the checkpoint's manifest.json")
    args = ap.parse_args(argv)
    try:
        res = evaluate(args.ckpt, args.data, text_table=args.text_table, what=tuple(args.what.split(",")),
                       heldout_fraction=args.heldout_fraction)
    except (pipeline.PipelineError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    prov = provenance()
    write_json(args.out, {"provenance": prov, **res})
    if args.update_manifest:
        path = pipeline.Path(args.ckpt)
        man = pipeline._read_manifest(path)
        man["evaluation"] = {"provenance": prov, "results_file": args.out,
                             **{k: v for k, v in res.items() if k not in ("ckpt", "data")}}
        pipeline._write_manifest(path, man)
    print(json.dumps(res, indent=1, default=float)[:4000])
    return 0


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    raise SystemExit(main())
