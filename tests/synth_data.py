"""A small dataset written through jvf.data's real shard writer, for tests that need no simulator."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from jvf import data
from jvf.data import GenerateConfig


def _corner_masks(hw: int) -> np.ndarray:
    """uint8 [hw, hw]: 1, 2, 3 on three 2 x 2 patches in the top-left corner, 0 elsewhere."""
    m = np.zeros((hw, hw), np.uint8)
    m[0:2, 0:2], m[0:2, 2:4], m[2:4, 0:2] = 1, 2, 3
    return m


def synthetic(root: Path, T: int = 10, E: int = 3, shards: int = 2, hw: int = 8, env: str = "pick") -> Path:
    """A dataset written through the real shard writer, with known successes and one diverged episode."""
    from envs.tasks import ALL_SPECS

    cfg = GenerateConfig(env=env, episodes=E * shards, shard_episodes=E, batch=E, steps=T, image_size=hw, seed=1)
    root.mkdir(parents=True)
    entries = []
    for s in range(shards):
        rng = np.random.default_rng(s)
        g = s * E + np.arange(E)
        a = {
            # frames/states encode (episode, t) so a sample can be traced back to where it came from
            "images": np.broadcast_to(((g[:, None] * 16 + np.arange(T + 1)[None]) % 256).astype(np.uint8)
                                      [:, :, None, None, None], (E, T + 1, hw, hw, 3)).copy(),
            # block k + 1 covers a fixed 2 x 2 corner patch of every frame (colour augmentation tests)
            "block_seg": np.broadcast_to(_corner_masks(hw), (E, T + 1, hw, hw)).copy(),
            "states": np.stack([np.broadcast_to(g[:, None], (E, T + 1)), np.broadcast_to(np.arange(T + 1), (E, T + 1))]
                               + [np.zeros((E, T + 1))] * 5, -1).astype(np.float32),
            "actions": rng.normal(size=(E, T, 7)).astype(np.float32),
            "success": np.zeros((E, T + 1, 16), bool),
            "done": np.zeros((E, T + 1), bool), "diverged": np.zeros((E, T + 1), bool),
            "objects": np.zeros((E, T + 1, data.OBJECT_DIM), np.float32),
            "specs": np.tile(ALL_SPECS[1 + s], (E, 1)).astype(np.int32),
            "reset_keys": rng.integers(0, 2**32, size=(E, 2), dtype=np.uint32),
            "block_colors": np.tile(np.arange(3, dtype=np.int32), (E, 1)),
            "bowl_colors": np.tile(np.array([3, 4], np.int32), (E, 1)),
            "is_expert": np.ones(E, bool), "episode_success": np.zeros(E, bool), "episode_index": g.astype(np.int64),
        }
        own = 1 + s
        a["success"][0, 6:, own] = True  # episode 0 of each shard succeeds at t = 6
        a["success"][0, 8:, 9] = True  # ... and also satisfies another instruction later
        a["episode_success"][0] = True
        if s == 1:
            a["diverged"][2, 4:] = True  # diverges on the 4th transition: valid_steps = 3
        a.update(data._episode_meta(a))
        texts = data._texts(cfg, s, a["specs"], a["block_colors"], a["bowl_colors"], a["instruction"])
        entries.append(data._commit_shard(root, s, a, texts))
    manifest = {"format": data.FORMAT, "config": cfg.to_json(), "shards": entries}
    manifest["counts"] = data._counts(manifest)
    data._write_manifest(root, manifest)
    return root
