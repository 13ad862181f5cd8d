"""Baseline B3, "Language-conditioned BC / DP": a flow-matching (diffusion-style) policy over action chunks,
behaviour-cloned from the demonstrations and conditioned on the instruction, with no world model and no value.

    u ~ pi(u | z_t, s_t, c)        u [H, 7] raw actions, z_t [N, D] frame latent, s_t [7] state, c [384] MiniLM

The network is the flow prior's (``jvf.flow``: a transformer over the H action tokens, cross-attending to the patch
tokens, conditioned by adaLN on MLP([sin-emb(tau), Dense(s)])), with the instruction embedding appended to the state
input: the policy's "state" is [s_t, c] (7 + 384), so language enters the same conditioning vector that tau and s do.
It reads the same frozen encoder's latents as the other planners (the write-up's B3 is end to end; here the visual
features are held equal across methods so that the comparison is of the planning, not of the encoder). The state's
part of the input normaliser is fitted on the data; the text part is left as the identity, so an embedding of an
unseen paraphrase is not blown up by a near-constant training dimension.

Training is behaviour cloning by flow matching on the expert chunks of the training episodes, each under its own
instruction's text; with probability ``paraphrase_prob`` the text is replaced by another train phrasing of the same
instruction. The planner ``bc`` (``jvf.planners.bc``) draws one chunk per step and runs it (no rollouts to rank).

    python -m jvf.policy train --ckpt checkpoints/drawer --data data/drawer_cpu   # -> checkpoints/drawer/policy/
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jvf import flow as flow_mod
from jvf import pipeline

Array = jax.Array
STAGE = "policy"
TEXT_DIM = 384


class PolicyError(ValueError):
    """Training or loading the B3 policy cannot go on as asked; the message says why."""


@dataclasses.dataclass(frozen=True)
class PolicyTrainConfig(pipeline.BaselineTrainConfig):
    """The prior's training settings (``pipeline`` config small: 2,000 steps of 64 at 5e-4)."""


def config_for(prior_cfg: flow_mod.FlowConfig) -> flow_mod.FlowConfig:
    """The policy's FlowConfig: the prior's, with the instruction embedding appended to the state input."""
    return dataclasses.replace(prior_cfg, state_dim=prior_cfg.state_dim + TEXT_DIM)


def policy_input(s: Array, c: Array) -> Array:
    """s [..., 7], c [..., 384] -> [..., 391], what the policy's flow reads as its state."""
    return jnp.concatenate([s, jnp.asarray(c, s.dtype)], axis=-1)


def sample(params, cfg: flow_mod.FlowConfig, key: Array, z: Array, s: Array, c: Array, num_steps: int) -> Array:
    """One chunk u [H, 7] (raw units) for z [N, D], s [7], c [384]."""
    if s.shape[-1] + c.shape[-1] != cfg.state_dim:
        raise PolicyError(f"the policy takes a state and a text of {cfg.state_dim} dims in all, got "
                          f"{s.shape[-1]} + {c.shape[-1]}")
    return flow_mod.sample(params, cfg, key, z, policy_input(s, c), num_steps)


def normalizer(u: np.ndarray, s: np.ndarray) -> dict:
    """flow.fit_normalizer on the actions u [M, 7] and states s [M', 7], the text dims' entries the identity."""
    stats = flow_mod.fit_normalizer(jnp.asarray(u), jnp.asarray(s))
    stats["s_mean"] = jnp.concatenate([stats["s_mean"], jnp.zeros(TEXT_DIM)])
    stats["s_std"] = jnp.concatenate([stats["s_std"], jnp.ones(TEXT_DIM)])
    return stats


def loss_fn(cfg: flow_mod.FlowConfig, batch_size: int, paraphrase_prob: float):
    """loss(params, dev, key) with dev = {"z" [E, T+1, N, D], and load_device_data's "actions", "states", "valid",
    "text", "instruction" (+ "text_spec", "text_table" for paraphrases)}: expert chunks, own-instruction texts."""
    H = cfg.H

    def loss(params, dev, key):
        k_aug, k_idx, k_flow = jax.random.split(key, 3)
        text = dev["text"]
        if paraphrase_prob > 0:
            text = pipeline.paraphrase_augmented(dev, k_aug, paraphrase_prob)["text"]
        ep, t = pipeline.sample_starts(k_idx, dev["valid"], H, batch_size)
        tt = t[:, None] + jnp.arange(H)[None]  # [B, H]
        c = text[ep, dev["instruction"][ep]]  # [B, 384], the episode's own instruction
        fb = {"u": dev["actions"][ep[:, None], tt].astype(jnp.float32), "z": dev["z"][ep, t],
              "s": policy_input(dev["states"][ep, t].astype(jnp.float32), c)}
        return flow_mod.loss(params, cfg, fb, k_flow)

    return loss


def train(ckpt_dir: str | Path, data_dir: str | Path, *, tcfg: PolicyTrainConfig = PolicyTrainConfig(),
          text_table: str | None = None, force: bool = False, progress: bool = True,
          command: str | None = None) -> dict:
    """Train the B3 policy on ``data_dir`` (the manifest's training episodes) with the frozen encoder of ``ckpt_dir``
    and the architecture of its prior; save it to ``ckpt_dir/policy``. -> its metrics (the held-out flow loss too)."""
    from jvf import checkpoint

    out = Path(ckpt_dir) / STAGE
    if checkpoint.latest_step(str(out)) is not None and not force:
        raise PolicyError(f"{str(out)!r} already holds a policy checkpoint; pass --force to replace it")
    try:
        _, prior_cfg = pipeline.load_stage(ckpt_dir, "prior")
        src = pipeline.frozen_latent_episodes(ckpt_dir, data_dir, "policy", text_table=text_table,
                                              phrasings=tcfg.paraphrase_prob > 0)
    except (pipeline.PipelineError, checkpoint.CheckpointError) as e:
        raise PolicyError(str(e)) from None
    cfg = config_for(prior_cfg)
    data = src["data"]
    valid = np.asarray(data["valid"])
    if not (valid >= cfg.H).any():
        raise PolicyError(f"no training episode has {cfg.H} valid steps (a whole chunk)")
    acts, sts = np.asarray(data["actions"]), np.asarray(data["states"])
    stats = normalizer(np.concatenate([acts[e, :valid[e]] for e in range(len(valid))]),
                       np.concatenate([sts[e, :valid[e] + 1] for e in range(len(valid))]))
    key = jax.random.key(tcfg.seed)
    params = flow_mod.set_normalizer(flow_mod.init(jax.random.fold_in(key, 0), cfg), stats)
    keep = ("actions", "states", "valid", "text", "instruction") + (
        ("text_spec", "text_table") if tcfg.paraphrase_prob > 0 else ())
    dev = {k: data[k] for k in keep} | {"z": jnp.asarray(src["z"])}
    try:
        params, last = pipeline.train_on_device_data(
            "policy", cfg, tcfg.stage(), params, loss_fn(cfg, tcfg.batch, tcfg.paraphrase_prob), dev,
            jax.random.fold_in(key, 1), progress=progress, labels_fn=flow_mod.freeze_norm)
    except pipeline.PipelineError as e:
        raise PolicyError(f"{e}; nothing was saved") from None
    metrics = {"train": last}
    held_eps = src["held_eps"]
    if len(held_eps):
        held = pipeline.load_device_data(src["ds"], held_eps, src["embed"])
        if (np.asarray(held["valid"]) >= cfg.H).any():
            hdev = {k: held[k] for k in ("actions", "states", "valid", "text", "instruction")}
            hdev["z"] = jnp.asarray(pipeline.encode_episodes(src["enc_params"], src["ecfg"], held["images"]))
            f = jax.jit(loss_fn(cfg, 256, 0.0))
            vals = [float(f(params, hdev, jax.random.key(i))[0]) for i in range(4)]
            metrics["heldout"] = {"episodes": int(len(held_eps)), "flow_loss": float(np.mean(vals)),
                                  "batches": 4, "batch": 256}
    extra = pipeline.baseline_meta(tcfg, data_dir, src, command)
    checkpoint.save(str(out), tcfg.steps, jax.device_get(params), cfg, extra=extra, metrics=metrics)
    print(f"[jvf] policy: saved {out} ({last['seconds']:.0f} s of training)", flush=True)
    return metrics


def load(ckpt_dir: str | Path):
    """-> (params, FlowConfig) of ``ckpt_dir/policy``; CheckpointError if it is missing, corrupt or not a
    language-conditioned flow."""
    from jvf import checkpoint

    params, cfg = pipeline.load_baseline(ckpt_dir, STAGE, flow_mod.FlowConfig, "planner bc, baseline B3,",
                                         "jvf.policy")
    if cfg.state_dim <= TEXT_DIM:
        raise checkpoint.CheckpointError(f"{str(Path(ckpt_dir) / STAGE)!r} holds a flow with state_dim "
                                         f"{cfg.state_dim}: not a language-conditioned policy (state + "
                                         f"{TEXT_DIM}-d text)")
    return params, cfg


def main(argv=None) -> int:
    return pipeline.baseline_train_main(argv, module="jvf.policy", doc=__doc__, train_fn=train,
                                        what="the language-conditioned flow policy of a checkpoint directory",
                                        config_cls=PolicyTrainConfig)


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    sys.exit(main())
