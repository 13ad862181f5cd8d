"""Baseline B2, "Language -> Latent + CEM": language aligned to the JEPA latent, then V-JEPA 2-AC's image-goal CEM.

This is the design the write-up argues against (section 6.3, B2), built here so that it can be measured. A small
network A maps the latent of the current camera frame and the instruction's MiniLM embedding to the latent of a frame
in which the instruction holds:

    z_g_hat = A(z_t, c) = z_t + f(z_t, c)        z_t, z_g_hat [N, D] (the frozen encoder's tokens), c [384]

f is a small transformer over the N tokens (a linear embedding of each token plus a learned position and the
projected instruction, ``depth`` pre-norm blocks, a linear head to D), so a token can see the whole scene (which
block is red) as well as the text. It is trained by regression, mean |A(z_t, c) - z_g|, on the generated dataset:
for every episode e and scene instruction j that holds at some valid step, the goal latent z_g is the encoded frame
of the first step t* at which j holds (the same state B1's expert goal image shows), and z_t is the frame of a step
t uniform in [0, t*]. Texts are each episode's scene instructions in its train phrasing, replaced with probability
``paraphrase_prob`` by another train phrasing (held-out paraphrases are never seen in training).

The planner ``cem-lang`` (``jvf.mpc``) computes z_g_hat = A(z_0, c) once per episode from the reset frame, then
plans exactly as B1 (``cem-image``) does, on ||z_hat_H - z_g_hat||_1.

    python -m jvf.align train --ckpt checkpoints/drawer --data data/drawer_cpu   # -> checkpoints/drawer/align/

The checkpoint's meta holds the command, the git revision, the dataset digest and the held-out metrics: the L1 of
A against two references, copy (z_g_hat = z_t: nothing moves) and the mean goal latent of the training pairs.
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jvf import nn, pipeline

Array = jax.Array
STAGE = "align"  # the checkpoint folder under a jvf.pipeline checkpoint directory
TEXT_DIM = 384


class AlignError(ValueError):
    """Training or loading the aligner cannot go on as asked; the message says why."""


@dataclasses.dataclass(frozen=True)
class AlignConfig:
    num_tokens: int = 16  # N, the encoder's tokens per frame
    embed_dim: int = 64  # D, the encoder's token width
    text_dim: int = TEXT_DIM
    width: int = 128
    depth: int = 2
    heads: int = 4
    mlp_ratio: float = 4.0

    def __post_init__(self):
        for name in ("num_tokens", "embed_dim", "text_dim", "width", "depth", "heads"):
            if getattr(self, name) < 1:
                raise ValueError(f"AlignConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.width % self.heads:
            raise ValueError(f"AlignConfig.width ({self.width}) must be a multiple of heads ({self.heads})")


@dataclasses.dataclass(frozen=True)
class AlignTrainConfig(pipeline.BaselineTrainConfig):
    steps: int = 3000
    lr: float = 1e-3
    warmup: int = 100
    weight_decay: float = 1e-4


def init(key: Array, cfg: AlignConfig) -> dict:
    k_tok, k_txt, k_pos, k_head, k_blocks = jax.random.split(key, 5)
    return {"tok": nn.init_dense(k_tok, cfg.embed_dim, cfg.width),
            "text": nn.init_dense(k_txt, cfg.text_dim, cfg.width),
            "pos": 0.02 * jax.random.normal(k_pos, (cfg.num_tokens, cfg.width)),  # [N, W]
            "blocks": [nn.init_block(k, cfg.width, cfg.heads, cfg.mlp_ratio)
                       for k in jax.random.split(k_blocks, cfg.depth)],
            "norm": nn.init_layer_norm(cfg.width),
            "head": nn.init_dense(k_head, cfg.width, cfg.embed_dim, scale=0.0)}  # f = 0 at init: A starts as copy


def apply(params: dict, cfg: AlignConfig, z: Array, c: Array) -> Array:
    """z [N, D] (the current frame's latent), c [384] (the instruction's embedding) -> z_g_hat [N, D]."""
    if z.shape != (cfg.num_tokens, cfg.embed_dim) or c.shape != (cfg.text_dim,):
        raise AlignError(f"align.apply takes z [{cfg.num_tokens}, {cfg.embed_dim}] and c [{cfg.text_dim}], got "
                         f"{tuple(z.shape)} and {tuple(c.shape)}")
    h = nn.dense(params["tok"], z) + params["pos"] + nn.dense(params["text"], c)[None]  # [N, W]
    for p in params["blocks"]:
        h = nn.block(p, h, num_heads=cfg.heads)
    return z + nn.dense(params["head"], nn.layer_norm(params["norm"], h))  # [N, D]


def l1(a: Array, b: Array) -> Array:
    """mean |a - b| over the last two axes (tokens, channels): B1's and B2's energy. [..., N, D] -> [...]."""
    return jnp.mean(jnp.abs(a - b), axis=(-2, -1))


# --------------------------------------------------------------------------------------------------------------------
# Training pairs
# --------------------------------------------------------------------------------------------------------------------
def goal_pairs(success: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """success [E, T+1, J] bool, valid [E] (valid steps per episode) -> [P, 3] int32 rows (episode, instruction j,
    t* = the first step <= valid at which j holds), one per (episode, instruction) that ever holds."""
    success = np.asarray(success, bool)
    E, T1, _ = success.shape
    ok = success & (np.arange(T1)[None, :, None] <= np.asarray(valid)[:, None, None])  # [E, T+1, J]
    ever = ok.any(axis=1)  # [E, J]
    first = ok.argmax(axis=1)  # [E, J]
    e, j = np.nonzero(ever)
    return np.stack([e, j, first[e, j]], axis=1).astype(np.int32)


def sample_batch(key: Array, z: Array, text: Array, pairs: Array, batch: int) -> dict:
    """A training batch from the device arrays: z [E, T+1, N, D] latents, text [E, J, 384], pairs [P, 3].
    -> {"z_t" [B, N, D], "c" [B, 384], "z_g" [B, N, D]} with t uniform in [0, t*]."""
    k_p, k_t = jax.random.split(key)
    row = pairs[jax.random.randint(k_p, (batch,), 0, pairs.shape[0])]  # [B, 3]
    e, j, t_star = row[:, 0], row[:, 1], row[:, 2]
    t = jnp.floor(jax.random.uniform(k_t, (batch,)) * (t_star + 1)).astype(jnp.int32)  # [B] in [0, t*]
    return {"z_t": z[e, t], "c": text[e, j], "z_g": z[e, t_star]}


def loss_fn(cfg: AlignConfig):
    def loss(params, batch, key):
        del key
        pred = jax.vmap(lambda zz, cc: apply(params, cfg, zz, cc))(batch["z_t"], batch["c"])  # [B, N, D]
        value = jnp.mean(l1(pred, batch["z_g"]))
        return value, {"l1": value, "copy_l1": jnp.mean(l1(batch["z_t"], batch["z_g"]))}

    return loss


def evaluate(params, cfg: AlignConfig, z: np.ndarray, text: np.ndarray, pairs: np.ndarray,
             mean_goal: np.ndarray) -> dict:
    """Held-out L1 over every pair at t = 0 (what the planner sees) and at every t in [0, t*].
    z [E, T+1, N, D], text [E, J, 384], pairs [P, 3]; mean_goal [N, D] (the training pairs' mean goal latent)."""
    f = jax.jit(jax.vmap(lambda zz, cc: apply(params, cfg, zz, cc)))
    out = {"pairs": int(len(pairs))}
    for name, every_t in (("t0", False), ("all_t", True)):
        rows = [(e, j, t_star, t) for e, j, t_star in pairs
                for t in (range(int(t_star) + 1) if every_t else [0])]
        if not rows:
            continue
        e, j, ts_, t = (np.asarray(x) for x in zip(*rows))
        z_t, z_g, c = z[e, t], z[e, ts_], text[e, j]
        pred = np.asarray(f(jnp.asarray(z_t), jnp.asarray(c)))
        out[name] = {"states": int(len(rows)), "model_l1": float(np.mean(np.abs(pred - z_g))),
                     "copy_l1": float(np.mean(np.abs(z_t - z_g))),
                     "mean_goal_l1": float(np.mean(np.abs(mean_goal[None] - z_g)))}
        out[name]["ratio_to_copy"] = out[name]["model_l1"] / max(out[name]["copy_l1"], 1e-12)
    return out


# --------------------------------------------------------------------------------------------------------------------
# Train and load
# --------------------------------------------------------------------------------------------------------------------
def train(ckpt_dir: str | Path, data_dir: str | Path, *, cfg: AlignConfig | None = None,
          tcfg: AlignTrainConfig = AlignTrainConfig(), text_table: str | None = None, force: bool = False,
          progress: bool = True, command: str | None = None) -> dict:
    """Train the aligner on ``data_dir`` with the frozen encoder of ``ckpt_dir`` and save it to ``ckpt_dir/align``.
    Training and held-out episodes are the checkpoint manifest's (``train_episodes``/``heldout_episodes``), so the
    aligner is judged on episodes no stage trained on. -> the checkpoint's metrics."""
    from jvf import checkpoint

    out = Path(ckpt_dir) / STAGE
    if checkpoint.latest_step(str(out)) is not None and not force:
        raise AlignError(f"{str(out)!r} already holds an aligner checkpoint; pass --force to replace it")
    try:
        src = pipeline.frozen_latent_episodes(ckpt_dir, data_dir, "align", text_table=text_table,
                                              phrasings=tcfg.paraphrase_prob > 0)
    except pipeline.PipelineError as e:
        raise AlignError(str(e)) from None
    data, z_train, held_eps = src["data"], src["z"], src["held_eps"]  # z_train [E, T+1, N, D]
    pairs = goal_pairs(np.asarray(data["success"]), np.asarray(data["valid"]))
    if len(pairs) == 0:
        raise AlignError(f"no instruction holds in any valid step of the {len(src['train_eps'])} training episodes: "
                         f"nothing to align to")
    cfg = cfg or AlignConfig(num_tokens=z_train.shape[2], embed_dim=z_train.shape[3])
    if (cfg.num_tokens, cfg.embed_dim) != z_train.shape[2:]:
        raise AlignError(f"AlignConfig takes [{cfg.num_tokens}, {cfg.embed_dim}] latents; the encoder gives "
                         f"{list(z_train.shape[2:])}")
    mean_goal = z_train[pairs[:, 0], pairs[:, 2]].mean(axis=0)  # [N, D]
    dev = {"z": jnp.asarray(z_train), "text": data["text"], "pairs": jnp.asarray(pairs)}
    if tcfg.paraphrase_prob > 0:
        dev.update({k: data[k] for k in ("text_spec", "text_table")})
    key = jax.random.key(tcfg.seed)
    params = init(jax.random.fold_in(key, 0), cfg)
    inner = loss_fn(cfg)

    def batch_loss(p, d, k):  # the batch is drawn inside the jitted step from the device arrays
        k_aug, k_b = jax.random.split(k)
        text = d["text"]
        if tcfg.paraphrase_prob > 0:
            text = pipeline.paraphrase_augmented(d, k_aug, tcfg.paraphrase_prob)["text"]
        return inner(p, sample_batch(k_b, d["z"], text, d["pairs"], tcfg.batch), k)

    print(f"[jvf] align: {len(pairs)} (episode, instruction) goal pairs, {nn.count_params(params):,} parameters",
          flush=True)
    try:
        params, last = pipeline.train_on_device_data("align", cfg, tcfg.stage(), params, batch_loss, dev,
                                                     jax.random.fold_in(key, 1), progress=progress)
    except pipeline.PipelineError as e:
        raise AlignError(f"{e}; nothing was saved") from None
    metrics = {"train": last}
    if len(held_eps):
        held = pipeline.load_device_data(src["ds"], held_eps, src["embed"])
        z_held = pipeline.encode_episodes(src["enc_params"], src["ecfg"], held["images"])
        hp = goal_pairs(np.asarray(held["success"]), np.asarray(held["valid"]))
        metrics["heldout"] = evaluate(params, cfg, z_held, np.asarray(held["text"]), hp, mean_goal)
        metrics["heldout"]["episodes"] = int(len(held_eps))
    extra = pipeline.baseline_meta(tcfg, data_dir, src, command, goal_pairs=int(len(pairs)))
    checkpoint.save(str(out), tcfg.steps, jax.device_get(params), cfg, extra=extra, metrics=metrics)
    print(f"[jvf] align: saved {out} ({last['seconds']:.0f} s of training)", flush=True)
    return metrics


def load(ckpt_dir: str | Path):
    """-> (params, AlignConfig) of ``ckpt_dir/align``; CheckpointError if it is missing or corrupt."""
    return pipeline.load_baseline(ckpt_dir, STAGE, AlignConfig, "planner cem-lang, baseline B2,", "jvf.align")


def main(argv=None) -> int:
    return pipeline.baseline_train_main(argv, module="jvf.align", doc=__doc__, train_fn=train,
                                        what="the language-to-latent aligner of a checkpoint directory",
                                        config_cls=AlignTrainConfig)


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    sys.exit(main())
